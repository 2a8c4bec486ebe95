"""The paper's experiments as recipes: every comparison and ablation table, the tokenizer
ablation included, as one job graph (`paper`: jobs, rows, the paper's numbers), the runner that
trains and evaluates it (`tables`) and the tables' Markdown (`markdown`).

Built from the library like any user script; nothing in the library imports it (the
`dcmotion tables` command does).
"""

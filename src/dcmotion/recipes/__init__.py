"""The paper's experiments as recipes: every comparison and ablation table as one job graph
(`paper`: jobs, rows, the paper's numbers), the runner that trains and evaluates it (`tables`),
the tables' Markdown (`markdown`) and the tokenizer ablation's rows (`tokenizer_ablation`).

Built from the library like any user script; nothing in the library imports it (the
`dcmotion tables` and `dcmotion ablate` commands do).
"""

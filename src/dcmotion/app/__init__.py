"""The application layer: the `dcmotion` command (`app.cli`), the web demo (`app.serve`) and
what both share (the bundled assets, process set-up, the JSON record of a motion).

It sits on top of the library: nothing else in dcmotion imports `dcmotion.app`.
"""

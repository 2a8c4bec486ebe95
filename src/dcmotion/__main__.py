"""`python -m dcmotion` runs the `dcmotion` command."""

import sys

from dcmotion.app.cli import main

if __name__ == "__main__":  # not when multiprocessing's spawn imports it (evaluate --workers)
    sys.exit(main())

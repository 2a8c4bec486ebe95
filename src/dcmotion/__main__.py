"""`python -m dcmotion` runs the `dcmotion` command."""

import sys

from dcmotion.cli import main

sys.exit(main())

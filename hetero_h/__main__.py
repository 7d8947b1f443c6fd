"""`python -m hetero_h ...` is the `hetero-h` command."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())

"""``python -m geoprior ...`` (also ``torchrun -m geoprior ...``): the same commands as the console script."""

import sys

from geoprior.cli import main

if __name__ == "__main__":
    sys.exit(main())

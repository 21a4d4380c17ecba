"""``python -m fmdepth_jax.weights.convert IN OUT``: the converter's command line."""

import sys

from fmdepth_jax.weights.convert.variables import main

if __name__ == "__main__":
    sys.exit(main())

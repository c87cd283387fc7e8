"""``python -m vrirl``: the same as the ``vrirl`` console script."""

import sys

from vrirl.cli import main

sys.exit(main())

"""``python -m fzascan.cli``: the ``fzascan`` console script."""

import sys

from . import main

sys.exit(main())

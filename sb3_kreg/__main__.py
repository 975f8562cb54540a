"""``python -m sb3_kreg``: the ``sb3-kreg`` command."""

import sys

from sb3_kreg.cli import main

sys.exit(main())

"""``python -m dgn_routing.cli``."""

import sys

from . import main

sys.exit(main())

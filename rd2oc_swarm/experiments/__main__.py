"""``python -m rd2oc_swarm.experiments NAME ...``: the same as ``rd2oc-swarm experiment NAME ...``."""

import sys

from . import main

sys.exit(main())

"""``python -m world``: run the world of a swarm (see :mod:`world.world`)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())

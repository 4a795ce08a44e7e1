"""``python -m agent``: run one agent of a swarm (see :mod:`agent.agent`)."""

import sys

from .agent import main

if __name__ == "__main__":
    sys.exit(main())

"""``python -m depthsync_flows.cli``: the ``depthsync`` command line."""
import sys

from depthsync_flows.cli import main

sys.exit(main())

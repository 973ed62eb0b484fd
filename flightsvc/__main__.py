"""``python -m flightsvc ...`` = the ``flightsvc`` command."""

import sys

from flightsvc.cli import main

sys.exit(main())

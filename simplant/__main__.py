"""``python -m simplant serve ...``."""

import sys

from simplant.cli import main

sys.exit(main())

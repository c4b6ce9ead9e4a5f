"""`python -m tools ...` is the `hunt` command."""

import sys

from tools.cli import main

sys.exit(main())

"""`python -m tools ...` is the `hunt` command (the launcher starts its children this way)."""

import sys

from tools.cli import main
from tools.launcher import die_with_parent

die_with_parent()
sys.exit(main())

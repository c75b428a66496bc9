"""`python -m jaxhydro.cli`: the `jaxhydro` command."""

import sys

from . import main

sys.exit(main())

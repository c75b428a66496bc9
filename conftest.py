"""Repository-wide pytest setup: the notebooks (run by nbmake as tests) take their small
sizes (JAXHYDRO_QUICK=1) unless the caller chose otherwise."""

import os

os.environ.setdefault("JAXHYDRO_QUICK", "1")

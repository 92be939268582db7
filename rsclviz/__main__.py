"""`python -m rsclviz ...` (also what `torchrun -m rsclviz` runs)."""

import sys

from rsclviz.cli import main

sys.exit(main())

"""`python -m cape.cli ...` (what `torchrun -m cape.cli train ...` runs): the same as the `cape` command."""

import sys

from cape.cli import main

sys.exit(main())

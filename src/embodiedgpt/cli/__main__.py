"""`python -m embodiedgpt.cli ...` (torchrun runs the trainer this way)."""

import sys

from embodiedgpt.cli import main

sys.exit(main())

"""``python -m qcar_jax.cli`` = the ``qcar`` command."""

import sys

from qcar_jax.cli import main

sys.exit(main())

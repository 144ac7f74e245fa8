"""``python -m carx_jax.report DIR``: the same as ``carx-jax-report DIR``."""

import sys

from carx_jax.report.cli import main

sys.exit(main())

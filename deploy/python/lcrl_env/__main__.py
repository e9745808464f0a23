"""``python -m lcrl_env``: see :mod:`lcrl_env.cli`."""

import sys

from .cli import main

sys.exit(main())

"""``python -m tchi_web``: the same as the ``tchi-web`` command."""

import sys

from tchi_web.cli import main

sys.exit(main())

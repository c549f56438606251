"""``python -m jaxdelay ...``: the same as the ``jaxdelay`` console script."""

from jaxdelay.cli import main

raise SystemExit(main())

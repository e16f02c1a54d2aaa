"""``python -m robustdrive.cli``: the ``robustdrive`` command."""

from robustdrive.cli import main

raise SystemExit(main())

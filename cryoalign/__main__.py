"""``python -m cryoalign``: the same entry point as the ``cryoalign`` command."""

from cryoalign.cli.main import main

raise SystemExit(main())

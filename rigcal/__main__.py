"""`python -m rigcal` is the `rigcal` command."""
from rigcal.app.cli import main

raise SystemExit(main())

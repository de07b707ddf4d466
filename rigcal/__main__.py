"""`python -m rigcal` is the `rigcal` command."""
from rigcal.cli import main

raise SystemExit(main())

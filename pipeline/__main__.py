"""`python -m pipeline` is the `stereo-distance` command."""

from pipeline.cli import main

raise SystemExit(main())

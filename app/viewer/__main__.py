"""`python -m app.viewer` = `gassidy-viewer`."""
import sys

from app.viewer.cli import main

sys.exit(main())

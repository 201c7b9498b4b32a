"""`python -m cli ...` is `gtrl ...`."""
import sys

from cli.main import main

sys.exit(main())

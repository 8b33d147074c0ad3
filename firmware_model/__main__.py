import sys

from firmware_model.cli import main

sys.exit(main())

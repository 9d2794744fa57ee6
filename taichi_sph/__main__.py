import sys

from taichi_sph.app.cli import console_main

sys.exit(console_main())

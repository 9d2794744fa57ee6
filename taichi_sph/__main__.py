import sys

from taichi_sph.app.cli import main

sys.exit(main())

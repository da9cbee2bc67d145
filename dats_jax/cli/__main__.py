import sys

from dats_jax.cli import main

sys.exit(main())

"""python -m dwg.train.body.freebody [--out DIR] [--check] [--anny-cache DIR]"""
import sys

from .cli import main

sys.exit(main())

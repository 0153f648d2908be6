"""Make the toy model/data helper (toy_model.py) importable from the tests in this folder."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

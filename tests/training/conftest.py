"""Make the crash-and-resume driver (toy_run_driver.py) importable from the tests in this folder."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

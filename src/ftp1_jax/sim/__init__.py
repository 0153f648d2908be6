"""JAX-native simulated tactile benchmark (MuJoCo MJX): one gripper scene, six UniVTAC-like tasks, five
simulated tactile sensors, scripted experts, FTP-1-contract data generation and closed-loop evaluation.

See docs/sim.md. Public API: :func:`generate`, :func:`evaluate`, :func:`load_checkpoint_policy`,
``TASK_NAMES``, ``SENSOR_NAMES``.
"""

from ftp1_jax.sim.api import evaluate
from ftp1_jax.sim.api import generate
from ftp1_jax.sim.api import load_checkpoint_policy
from ftp1_jax.sim.tactile import SENSOR_NAMES
from ftp1_jax.sim.tasks import TASK_NAMES

__all__ = ["SENSOR_NAMES", "TASK_NAMES", "evaluate", "generate", "load_checkpoint_policy"]

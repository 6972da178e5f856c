"""fibredem engine: a numba DEM of fibres as chains of bonded spheres.

Import on its own (``import engine``); nothing here knows about the web or queues.
"""
import os

# numba's OpenMP layer scales better than TBB on the short loops of a DEM step (measured on 2 cores);
# set before numba builds its first parallel kernel. A user's own NUMBA_THREADING_LAYER wins.
os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")

from .errors import StabilityError, TimeStepError  # noqa: E402
from .scene import Box, FibreMaterial, Scene, Wall  # noqa: E402
from .simulation import Simulation  # noqa: E402

__version__ = "0.1.0"

__all__ = ["Box", "FibreMaterial", "Scene", "Simulation", "StabilityError", "TimeStepError", "Wall",
           "__version__"]

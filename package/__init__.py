"""vismem: the visual memory of robotic interestingness, from PyTorch training to the drone.

The subpackages come from the repository's top-level folders:
``vismem.models`` (PyTorch), ``vismem.export`` (ONNX export), ``vismem.runtime``
(torch-free onboard loop) and ``vismem.tools`` (metrics, benchmarks, the command line).
"""

from vismem._version import __version__

__all__ = ["__version__"]

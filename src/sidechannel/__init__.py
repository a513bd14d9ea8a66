"""sidechannel: CNNs that take a main-channel grid plus a short side-channel vector.

Implements Zhou & Hauser, "Incorporating Side-Channel Information into Convolutional
Neural Networks for Robotic Tasks" (ICRA 2017): the fusion architectures (Section III),
the test problems (Section IV) and the comparison (Section V).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sidechannel")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"

from sidechannel import _moved  # noqa: E402
from sidechannel.errors import UserError  # noqa: E402

_moved.install()  # the import paths of 0.2 that moved (sidechannel.compare, ...) keep working

__all__ = ["Predictor", "UserError", "__version__"]


def __getattr__(name: str):
    # `sidechannel.Predictor` without importing torch for every `import sidechannel`.
    if name == "Predictor":
        from sidechannel.deploy.predict import Predictor

        return Predictor
    raise AttributeError(f"module 'sidechannel' has no attribute {name!r}")

"""The fusion architectures (paper Section III), one module per family.

    baseline    the standard CNN on the main channel only      baseline.py
    activation  side -> FC net -> map multiplying the input     activation.py
    mixin       side joins the flattened conv features          mixin.py
    stack       side tiled as extra input channels              stack.py
    kernel      side -> FC nets -> per-example conv kernels     kernel.py

Beyond the paper: the extensions its conclusion proposes (Section VI) and two modern peers.

    activation-deconv  activation map grown by transposed convs   activation_deconv.py
    hybrid             activation map + mix-in                     hybrid.py
    compact-stack      side -> FC net -> k channels, stacked       compact_stack.py
    film               per-channel scale and shift after each conv film.py
    coordconv          coordinate channels stacked, plus mix-in    coordconv.py

Shared pieces: the layer notation (spec.py), conv and FC stages (blocks.py), the common
interface and input checks (base.py), the registry (registry.py), sizes (summary.py).
"""

# Imported in the paper's order, which is the registry's order, then the extensions.
from sidechannel.models import baseline, activation, mixin, stack, kernel  # noqa: F401,I001  (register)
from sidechannel.models import activation_deconv, hybrid, compact_stack, film, coordconv  # noqa: F401,I001  (register)
from sidechannel.models.base import SideChannelNet
from sidechannel.models.registry import arch_family, build_model, list_models, model_options, parse_arch, register_model
from sidechannel.models.spec import parse_spec, resolve_spec

__all__ = [
    "SideChannelNet",
    "arch_family",
    "build_model",
    "list_models",
    "model_options",
    "parse_arch",
    "parse_spec",
    "register_model",
    "resolve_spec",
]

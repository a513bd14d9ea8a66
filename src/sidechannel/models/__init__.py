"""The fusion architectures (paper Section III), one module per family.

    baseline    the standard CNN on the main channel only      baseline.py
    activation  side -> FC net -> map multiplying the input     activation.py
    mixin       side joins the flattened conv features          mixin.py
    stack       side tiled as extra input channels              stack.py
    kernel      side -> FC nets -> per-example conv kernels     kernel.py

Beyond the paper: the extensions its conclusion proposes (Section VI) and two modern peers.

    activation-deconv  activation map grown by transposed convs   activation_deconv.py
    activation-coord   activation map: one MLP of (cell, side)    activation_coord.py
    activation-points  activation map: bumps at learned positions activation_points.py
    hybrid             activation map + mix-in                     hybrid.py
    compact-stack      side -> FC net -> k channels, stacked       compact_stack.py
    film               per-channel scale and shift after each conv film.py
    coordconv          coordinate channels stacked, plus mix-in    coordconv.py

Plugins add their own after these (entry point group `sidechannel.models`, see
sidechannel/plugins.py).

Shared pieces: the layer notation and a grid's default network (spec.py), conv and FC
stages (blocks.py), the common interface and input checks (base.py), the registry
(registry.py), sizes (summary.py).

A module built here takes main (B, 1, *grid) float and side (B, d) float, scaled as the
trainer scales them (sidechannel.normalize), and returns (B, out_dim) logits or a scaled
value: the one place with a channel axis (docs/guides/using-a-model.md, "Shapes"; a loop
of your own: docs/guides/own-loop.md).
"""

# Imported in the paper's order, which is the registry's order, then the extensions.
from sidechannel.models import baseline, activation, mixin, stack, kernel  # noqa: F401,I001  (register)
from sidechannel.models import activation_deconv, activation_coord, activation_points, hybrid, compact_stack, film, coordconv  # noqa: F401,I001  (register)
from sidechannel.models.base import SideChannelNet
from sidechannel.models.registry import _REGISTRY, arch_family, build_model, list_models, model_options, parse_arch, register_model
from sidechannel.models.spec import default_spec, parse_spec, resolve_spec
from sidechannel.plugins import MODELS as _GROUP, PluginError as _PluginError, load_plugins as _load_plugins, what as _what


# The paper's four fusion families and its baseline, as Table II's columns name and order
# them; every other family is an extension beyond the paper.
PAPER_FAMILIES = {"activation": "Act", "mixin": "Mix-In", "stack": "Stack", "kernel": "Kernel", "baseline": "Base"}


def is_paper_arch(arch: str) -> bool:
    """Whether `arch` (with options, e.g. `activation:hidden=1000`) is of one of the paper's families."""
    return arch_family(arch) in PAPER_FAMILIES


def _register_plugin(ep, obj) -> None:
    # A class (a module registered its architectures as it was imported), under the
    # entry point's name unless it registered itself under that name.
    if not (isinstance(obj, type) and issubclass(obj, SideChannelNet)):
        raise _PluginError(f"{_what(obj)} is not an architecture (a subclass of sidechannel.models.SideChannelNet)")
    registered = next((name for name, cls in _REGISTRY.items() if cls is obj), None)
    if registered is None:
        register_model(ep.name)(obj)
    elif registered != ep.name:
        raise _PluginError(
            f"{_what(obj)} is registered already, as architecture {registered!r}; the entry point would give it a second name, {ep.name!r}"
        )


_load_plugins(_GROUP, _register_plugin)  # last: a plugin imports the names above

__all__ = [
    "PAPER_FAMILIES",
    "SideChannelNet",
    "arch_family",
    "build_model",
    "default_spec",
    "is_paper_arch",
    "list_models",
    "model_options",
    "parse_arch",
    "parse_spec",
    "register_model",
    "resolve_spec",
]

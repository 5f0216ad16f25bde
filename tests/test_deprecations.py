"""Renamed public names: each old name still works for one release and says what replaced it (removed in 0.3.0)."""

import importlib
import sys
import warnings

import pytest

import pfd_gym.monitors as monitors
import pfd_gym.monitors.perturbed_variants as perturbed_variants
import pfd_gym.perturb.variant_hooks as variant_hooks
from pfd_gym.monitors import reference


def _fresh_import(name: str):
    """Import ``name`` anew, so that its module-level deprecation warning fires even if it was imported before."""
    sys.modules.pop(name, None)
    return importlib.import_module(name)


@pytest.mark.parametrize(
    "old, new, names",
    [
        ("pfd_gym.perturb.variants", "pfd_gym.perturb.variant_hooks",
         ["Term", "base_only", "forward_hooks", "split_rows", "variants_hook"]),
        ("pfd_gym.monitors.variants", "pfd_gym.monitors.perturbed_variants", ["MODES", "PerturbedVariants"]),
    ],
)
def test_the_old_module_path_still_imports_and_warns(old, new, names):
    with pytest.warns(DeprecationWarning, match=rf"{old} is renamed {new}.*0\.3\.0"):
        module = _fresh_import(old)
    target = importlib.import_module(new)
    for name in names:
        assert getattr(module, name) is getattr(target, name)


def test_recorder_is_input_recorder_and_warns():
    with pytest.warns(DeprecationWarning, match=r"Recorder is renamed InputRecorder.*0\.3\.0"):
        from pfd_gym.monitors import Recorder
    assert Recorder is monitors.InputRecorder
    with pytest.warns(DeprecationWarning, match=r"Recorder is renamed InputRecorder"):
        assert reference.Recorder is reference.InputRecorder


def test_the_new_names_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert monitors.InputRecorder is reference.InputRecorder
        assert perturbed_variants.PerturbedVariants.__name__ == "PerturbedVariants"
        assert callable(variant_hooks.variants_hook)


def test_unknown_names_still_raise():
    with pytest.raises(AttributeError):
        monitors.NoSuchMonitor  # noqa: B018
    with pytest.raises(AttributeError):
        reference.NoSuchThing  # noqa: B018

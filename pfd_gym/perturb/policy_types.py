"""What pfd-gym knows about each lerobot policy type, in one table (as peft keeps its target-module mapping).

For every type: where PFD perturbs (a glob over module names, the first layer
left out), the default sigma and the benchmark's sigma grid, how its layers
lay out a batch, how a monitor calls it (the adapter) and which module's input
is the action-token embedding of the embedding baselines.  A policy type that
is not here still works with explicit ``targets=[...]``, ``sigma=`` and
``embedding_module=``.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass

from torch import nn

from .adapters import PiAdapter, PolicyAdapter, SmolVLAAdapter


@dataclass(frozen=True)
class TargetGroup:
    """Some ``nn.Linear`` layers of a policy: a glob over module names, with or without its first layer."""

    pattern: str
    skip_first: bool = True  # leave the match with the lowest layer index out


@dataclass(frozen=True)
class PolicyType:
    """One lerobot policy family."""

    targets: str  # glob over module names: PFD's preset targets
    sigma: float  # default perturbation scale: pfd-choose-sigma's label-free rule on the type's reference policy
    sigma_grid: tuple[float, ...]  # the benchmark's sweep
    embedding_module: str | None  # its input is e_t (B, H, D) for PCA-KMeans and RND
    adapter: type[PolicyAdapter] = PolicyAdapter
    skip_first: bool = True  # leave the target with the lowest layer index unperturbed
    # (glob over module names, batch axis) for layers whose inputs do not put the batch on axis 0;
    # it holds for any target of the policy, preset or not
    layouts: tuple[tuple[str, int], ...] = ()
    # named target sets beside the preset, for "where to perturb" (`targets="expert"`, ...; pfd-bench's
    # --target-ablation): (name, groups); "preset" is always the preset itself
    target_sets: tuple[tuple[str, tuple[TargetGroup, ...]], ...] = ()

    @property
    def preset_groups(self) -> tuple[TargetGroup, ...]:
        return (TargetGroup(self.targets, self.skip_first),)

    @property
    def target_set_names(self) -> tuple[str, ...]:
        return ("preset", *(name for name, _ in self.target_sets))

    def target_set(self, name: str) -> tuple[TargetGroup, ...]:
        """The groups of the named target set (``"preset"``: the preset's own)."""
        if name == "preset":
            return self.preset_groups
        sets = dict(self.target_sets)
        if name not in sets:
            raise ValueError(f"no target set {name!r} for this policy type; named sets: {', '.join(self.target_set_names)}")
        return sets[name]

    def batch_dim(self, name: str) -> int:
        """The batch (and variant) axis of module ``name``'s input and output."""
        for pattern, dim in self.layouts:
            if fnmatch.fnmatchcase(name, pattern):
                return dim
        return 0


_PI_TARGETS = "model.paligemma_with_expert.paligemma.model.language_model.layers.*.mlp.down_proj"
_PI = "model.paligemma_with_expert."
_SMOLVLA = "model.vlm_with_expert."
_SMOLVLA_TARGETS = _SMOLVLA + "vlm.model.text_model.layers.*.mlp.down_proj"
_ACT_TARGETS = "model.encoder.layers.*.linear2"


def _with_all(preset: str, skip_first: bool, sets: dict[str, tuple[TargetGroup, ...]]):
    """``sets`` plus ``"all"``: the preset's groups and every group of ``sets``."""
    groups = [TargetGroup(preset, skip_first)] + [g for gs in sets.values() for g in gs]
    return (*sets.items(), ("all", tuple(groups)))


#: Where else to perturb, per family: the same kind of layer as the preset (the MLP's
#: output projection, every layer but the first) in the action expert and in the vision encoder; ACT's
#: decoder (one layer in lerobot's default and in act_mw4, so none is left out); "all": the preset and those.
_PI_SETS = _with_all(_PI_TARGETS, True, {
    "expert": (TargetGroup(_PI + "gemma_expert.model.layers.*.mlp.down_proj"),),
    "vision": (TargetGroup(_PI + "paligemma.model.vision_tower.vision_model.encoder.layers.*.mlp.fc2"),),
})
#: the sweep of a policy type without one of its own
DEFAULT_SIGMA_GRID = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0)

POLICY_TYPES: dict[str, PolicyType] = {
    "smolvla": PolicyType(
        targets=_SMOLVLA_TARGETS,
        sigma=0.2,  # the label-free rule on smolvla_mw4 (docs/sigma.md; pfd_gym/assets/sigma_rule)
        sigma_grid=DEFAULT_SIGMA_GRID,
        embedding_module="model.action_out_proj",
        adapter=SmolVLAAdapter,
        target_sets=_with_all(_SMOLVLA_TARGETS, True, {
            "expert": (TargetGroup(_SMOLVLA + "lm_expert.layers.*.mlp.down_proj"),),
            "vision": (TargetGroup(_SMOLVLA + "vlm.model.vision_model.encoder.layers.*.mlp.fc2"),),
        }),
    ),
    # the paper's pi0.5 value: no trained pi0 here to run the rule on
    "pi0": PolicyType(_PI_TARGETS, sigma=0.6, sigma_grid=DEFAULT_SIGMA_GRID,
                      embedding_module="model.action_out_proj", adapter=PiAdapter, target_sets=_PI_SETS),
    "pi05": PolicyType(_PI_TARGETS, sigma=0.6, sigma_grid=DEFAULT_SIGMA_GRID,
                       embedding_module="model.action_out_proj", adapter=PiAdapter, target_sets=_PI_SETS),
    # ACT's transformers (encoder, decoder, VAE encoder) are sequence-first: (S, B, D) inside their layers.
    "act": PolicyType(
        targets=_ACT_TARGETS,
        sigma=0.1,  # the label-free rule on act_mw4 (docs/sigma.md; pfd_gym/assets/sigma_rule)
        sigma_grid=(0.01, 0.02, 0.05, 0.1, 0.2, 0.5),
        embedding_module="model.action_head",
        layouts=(("model.encoder.*", 1), ("model.decoder.*", 1), ("model.vae_encoder.*", 1)),
        target_sets=_with_all(_ACT_TARGETS, True, {
            "decoder": (TargetGroup("model.decoder.layers.*.linear2", skip_first=False),),
        }),
    ),
}


def target_set_names() -> tuple[str, ...]:
    """Every target-set name some policy type defines, ``"preset"`` first."""
    names = {n: None for info in POLICY_TYPES.values() for n in info.target_set_names}
    return tuple(names)


def policy_type(policy: nn.Module) -> str | None:
    """The lerobot policy type (``config.type`` or the class's ``name``), if any."""
    config = getattr(policy, "config", None)
    kind = getattr(config, "type", None) or getattr(policy, "name", None)
    return kind if isinstance(kind, str) else None


def known_type(policy: nn.Module) -> PolicyType | None:
    """The table's entry for ``policy``'s type, or ``None``."""
    return POLICY_TYPES.get(policy_type(policy))


def require_known_type(policy: nn.Module) -> PolicyType:
    info = known_type(policy)
    if info is None:
        raise ValueError(
            f"no target preset for policy type {policy_type(policy)!r} ({type(policy).__name__}); presets exist "
            f"for {sorted(POLICY_TYPES)}. Pass targets=[glob patterns over module names] instead, e.g. "
            f"targets=['model.encoder.layers.*.mlp.fc2']"
        )
    return info


def adapter_for(policy: nn.Module) -> PolicyAdapter:
    """How a monitor calls ``policy`` (the generic adapter for a type not in the table)."""
    info = known_type(policy)
    return (info.adapter if info else PolicyAdapter)(policy)

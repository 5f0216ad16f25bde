"""Edit the looks of a loaded Meta-World model and put them back.

The model is shared by all episodes of an env, so every change is undone at
the next reset: `SceneEditor` keeps a copy of every field it touches.
"""

from __future__ import annotations

import mujoco
import numpy as np

from .render import FastRenderer
from .shifts import Appearance, checker_texture

#: Top-level bodies that are not task objects: table, walls, robot, mocap.
_NON_OBJECT_BODIES = {"tablelink", "retainingwall", "base", "mocap"}
#: The table's material in every Meta-World v3 scene.
_TABLE_MATERIAL = "table_wood"


def _visible(model: mujoco.MjModel, geom: int) -> bool:
    """Whether a geom is drawn by default (groups 0-2, not fully transparent)."""
    if model.geom_group[geom] > 2:
        return False
    mat = model.geom_matid[geom]
    alpha = model.mat_rgba[mat][3] if mat >= 0 else model.geom_rgba[geom][3]
    return alpha > 0


def object_geoms(model: mujoco.MjModel) -> list[int]:
    """Visible geoms of the task objects: every top-level body but table, walls and robot."""
    roots = {
        b
        for b in range(1, model.nbody)
        if model.body_parentid[b] == 0 and model.body(b).name.lower() not in _NON_OBJECT_BODIES
    }
    return [g for g in range(model.ngeom) if model.body_rootid[model.geom_bodyid[g]] in roots and _visible(model, g)]


class SceneEditor:
    """Apply an `Appearance` to `model`; `restore()` brings back the defaults."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.obj_geoms = object_geoms(model)
        self.table_mat = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, _TABLE_MATERIAL)
        self.table_tex = (
            int(model.mat_texid[self.table_mat, mujoco.mjtTextureRole.mjTEXROLE_RGB])
            if self.table_mat >= 0
            else -1
        )
        self._saved = {
            "geom_rgba": model.geom_rgba.copy(),
            "geom_matid": model.geom_matid.copy(),
            "mat_rgba": model.mat_rgba.copy(),
            "light_diffuse": model.light_diffuse.copy(),
            "light_ambient": model.light_ambient.copy(),
            "head_diffuse": model.vis.headlight.diffuse.copy(),
            "head_ambient": model.vis.headlight.ambient.copy(),
        }
        self._tex_slice = None
        if self.table_tex >= 0:
            adr = int(model.tex_adr[self.table_tex])
            size = int(model.tex_height[self.table_tex] * model.tex_width[self.table_tex] * model.tex_nchannel[self.table_tex])
            self._tex_slice = slice(adr, adr + size)
            self._saved["tex"] = model.tex_data[self._tex_slice].copy()
        self._texture_changed = False

    def object_rgb(self) -> np.ndarray:
        """Mean default colour of the task objects (material colour where they have one)."""
        if not self.obj_geoms:
            return np.full(3, 0.5)
        return np.mean([self._default_rgba(g)[:3] for g in self.obj_geoms], axis=0)

    def table_rgba(self) -> np.ndarray:
        """Default colour of the table material (it multiplies the wood texture)."""
        if self.table_mat < 0:
            return np.array([1.0, 1.0, 1.0, 1.0])
        return self._saved["mat_rgba"][self.table_mat].copy()

    def _default_rgba(self, geom: int) -> np.ndarray:
        mat = self._saved["geom_matid"][geom]
        return self._saved["mat_rgba"][mat] if mat >= 0 else self._saved["geom_rgba"][geom]

    def restore(self, renderer: FastRenderer | None) -> None:
        """Put every field this editor may change back to the model's default."""
        m, s = self.model, self._saved
        m.geom_rgba[:] = s["geom_rgba"]
        m.geom_matid[:] = s["geom_matid"]
        m.mat_rgba[:] = s["mat_rgba"]
        m.light_diffuse[:] = s["light_diffuse"]
        m.light_ambient[:] = s["light_ambient"]
        m.vis.headlight.diffuse[:] = s["head_diffuse"]
        m.vis.headlight.ambient[:] = s["head_ambient"]
        if self._texture_changed:
            m.tex_data[self._tex_slice] = s["tex"]
            self._upload(renderer)
            self._texture_changed = False

    def apply(self, look: Appearance, renderer: FastRenderer | None) -> None:
        """Change the model to `look` (call `restore` first)."""
        m = self.model
        if look.table_rgba is not None and self.table_mat >= 0:
            m.mat_rgba[self.table_mat] = look.table_rgba
        if look.table_pattern is not None and self._tex_slice is not None:
            colours, squares, weight = look.table_pattern
            tex = self.table_tex
            h, w, c = int(m.tex_height[tex]), int(m.tex_width[tex]), int(m.tex_nchannel[tex])
            wood = self._saved["tex"].reshape(h, w, c).astype(np.float32)
            pattern = checker_texture(h, w, colours, squares).astype(np.float32)
            if c == 4:
                pattern = np.concatenate([pattern, wood[..., 3:]], axis=-1)
            mixed = (1 - weight) * wood + weight * pattern
            m.tex_data[self._tex_slice] = mixed.astype(np.uint8).ravel()
            self._texture_changed = True
            self._upload(renderer)
        if look.light_scale is not None:
            m.light_diffuse[:] = self._saved["light_diffuse"] * look.light_scale
            m.light_ambient[:] = self._saved["light_ambient"] * look.light_scale
            m.vis.headlight.diffuse[:] = self._saved["head_diffuse"] * look.light_scale
            m.vis.headlight.ambient[:] = self._saved["head_ambient"] * look.light_scale
        if look.obj_rgb is not None and look.obj_weight > 0:
            for i, g in enumerate(self.obj_geoms):
                own = self._default_rgba(g)
                # The geom colour is only used without a material (and its texture).
                m.geom_matid[g] = -1
                rgb = (1 - look.obj_weight) * own[:3] + look.obj_weight * look.obj_rgb
                if look.obj_second_rgb is not None and i % 2 == 1:
                    w = look.obj_second_weight
                    rgb = (1 - w) * rgb + w * look.obj_second_rgb
                m.geom_rgba[g, :3] = rgb
                m.geom_rgba[g, 3] = own[3]

    def _upload(self, renderer: FastRenderer | None) -> None:
        if renderer is not None and self.table_tex >= 0:
            renderer.upload_texture(self.table_tex)

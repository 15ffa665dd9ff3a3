"""clbump: bump mapping as an image-space OpenCL pipeline on PoCL.

Methods: ``blinn`` (exact per-pixel Blinn 1978, the reference), ``emboss``
(Peercy et al. 1997: render, shift, subtract, add diffuse, in an accumulation
buffer) and ``normalmap`` (a tangent-space normal texture). The contract that
fixes what an image means is ``SCENE.md`` (summarised in the README).

>>> import clbump
>>> scene = clbump.load_scene(clbump.default_scene_path())
>>> image, report = clbump.render(scene)
"""

from .errors import InputError
from .mesh import Mesh, load_mesh
from .resources import data_dir
from .render import RenderReport, Renderer, render
from .scene import Scene, load_scene, scene_from_dict
from .textures import load_height_map

__all__ = ["InputError", "Mesh", "load_mesh", "RenderReport", "Renderer", "render", "Scene",
           "load_scene", "scene_from_dict", "load_height_map", "default_scene_path"]
__version__ = "0.1.0"


def default_scene_path() -> str:
    """Path of the bundled default scene (the seed's cylinder with bricks)."""
    return str(data_dir("meshes") / "default.toml")

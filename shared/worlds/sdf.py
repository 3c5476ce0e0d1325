"""Gazebo SDF importer: the static boxes and cylinders of a ``<world>``.

Only ``<collision>`` geometry counts (visuals are ignored, so are ``<plane>`` ground planes).
Poses are 4x4 homogeneous transforms composed down the tree world -> model (-> nested model) ->
link -> collision, each ``<pose>`` being x y z roll pitch yaw with R = Rz(yaw) Ry(pitch) Rx(roll)
(``degrees="true"`` and ``rotation_format="quat_xyzw"`` are honoured). ``<pose relative_to="f">``
is resolved against the frames of the enclosing scope (its models, links and ``<frame>``
elements, ``__model__`` and ``world``), following SDF 1.7+ frame semantics. ``<include>``
elements are replaced by the model they name, found as ``<dir>/<name>/model.config`` (its
``<sdf>`` entry) or ``<dir>/<name>/model.sdf`` in a model path; the include's ``<name>``,
``<pose>`` and ``<static>`` override the model's own. The stock ``ground_plane`` and ``sun``
models are skipped. Any other geometry (mesh, sphere, capsule, ...) raises :class:`SdfError`
naming the collision.
"""

from __future__ import annotations

import copy
import math
import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.worlds.model import Box, Cylinder, Solid, rotation_rpy

STOCK_SKIPPED_MODELS = frozenset({"ground_plane", "ground plane", "sun"})  # non-obstacle stock includes
MODEL_PATH_ENV = ("GZ_SIM_RESOURCE_PATH", "IGN_GAZEBO_RESOURCE_PATH", "GAZEBO_MODEL_PATH")
_MAX_INCLUDE_DEPTH = 16


class SdfError(ValueError):
    """An SDF file that cannot be imported; the message names the file and the element."""


@dataclass(frozen=True)
class SdfWorld:
    """The importable content of an SDF world."""

    name: str
    solids: tuple[Solid, ...]  # named model/link/collision, nested models joined with '::'
    ground_planes: int  # <plane> collisions skipped
    skipped_includes: tuple[str, ...]  # stock includes (ground plane, sun) that were not resolved


def default_model_path() -> list[Path]:
    """Model directories from the Gazebo resource path variables (Gazebo Sim, Ignition, Classic)."""
    dirs: list[Path] = []
    for var in MODEL_PATH_ENV:
        dirs += [Path(p) for p in os.environ.get(var, "").split(os.pathsep) if p]
    return dirs


def _floats(text: str | None, count: int, where: str) -> list[float]:
    try:
        values = [float(v) for v in (text or "").split()]
    except ValueError:
        values = []
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise SdfError(f"{where}: expected {count} numbers, got {text!r}")
    return values


def _pose_matrix(pose: ET.Element | None, where: str) -> np.ndarray:
    """4x4 transform of a <pose> element (identity when absent or empty)."""
    T = np.eye(4)
    if pose is None or not (pose.text or "").strip():
        return T
    if pose.get("rotation_format", "euler_rpy") == "quat_xyzw":
        x, y, z, qx, qy, qz, qw = _floats(pose.text, 7, f"{where} <pose>")
        n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
        qx, qy, qz, qw = qx / n, qy / n, qz / n, qw / n
        T[:3, :3] = [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    else:
        x, y, z, roll, pitch, yaw = _floats(pose.text, 6, f"{where} <pose>")
        if pose.get("degrees", "false").lower() == "true":
            roll, pitch, yaw = map(math.radians, (roll, pitch, yaw))
        T[:3, :3] = rotation_rpy(roll, pitch, yaw)
    T[:3, 3] = (x, y, z)
    return T


def rpy_from_matrix(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


class _Scope:
    """Frames of one model (or of the world): pose of each named child frame in the scope frame."""

    def __init__(self, element: ET.Element, where: str) -> None:
        self.where = where
        self.children = {
            el.get("name", ""): el for el in element if el.tag in ("model", "link", "frame") and el.get("name")
        }
        self._cache: dict[str, np.ndarray] = {}
        self._resolving: set[str] = set()

    def frame(self, name: str) -> np.ndarray:
        """Pose of frame ``name`` in the scope frame."""
        if name in ("", "__model__", "world"):
            return np.eye(4)
        if name in self._cache:
            return self._cache[name]
        if name not in self.children:
            raise SdfError(f"{self.where}: relative_to/attached_to names unknown frame '{name}'")
        if name in self._resolving:
            raise SdfError(f"{self.where}: frame '{name}' is defined in a cycle")
        self._resolving.add(name)
        el = self.children[name]
        base = el.get("attached_to", "") if el.tag == "frame" else ""
        T = self.pose_of(el, default_base=base)
        self._resolving.discard(name)
        self._cache[name] = T
        return T

    def pose_of(self, element: ET.Element, default_base: str = "") -> np.ndarray:
        """Pose of a child element in the scope frame, honouring <pose relative_to>."""
        pose = element.find("pose")
        relative_to = pose.get("relative_to") if pose is not None else None
        base = self.frame(relative_to if relative_to is not None else default_base)
        return base @ _pose_matrix(pose, f"{self.where}/{element.get('name', element.tag)}")


def _find_model_file(uri: str, base_dir: Path, model_path: Sequence[Path]) -> Path | None:
    """The SDF file an include URI names, or None when it cannot be found."""
    if uri.startswith("model://"):
        name = uri.removeprefix("model://").strip("/")
        candidates = [d / name for d in model_path]
    elif uri.startswith(("http://", "https://")):
        return None
    else:
        target = Path(uri.removeprefix("file://"))
        candidates = [target if target.is_absolute() else base_dir / target]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
        config = candidate / "model.config"
        if config.is_file():
            try:
                sdf_entry = ET.parse(config).getroot().find("sdf")
            except ET.ParseError as error:
                raise SdfError(f"{config}: cannot parse: {error}") from None
            if sdf_entry is not None and sdf_entry.text:
                return candidate / sdf_entry.text.strip()
        if (candidate / "model.sdf").is_file():
            return candidate / "model.sdf"
    return None


def _parse_xml(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except (OSError, ET.ParseError) as error:
        raise SdfError(f"{path}: cannot parse SDF: {error}") from None


def _expand_includes(
    parent: ET.Element, base_dir: Path, model_path: Sequence[Path], skipped: list[str], depth: int = 0
) -> None:
    """Replace every <include> below ``parent`` by the <model> it names (in place)."""
    for index, child in enumerate(list(parent)):
        if child.tag != "include":
            _expand_includes(child, base_dir, model_path, skipped, depth)
            continue
        uri = (child.findtext("uri") or "").strip()
        stock = uri.rstrip("/").rsplit("/", 1)[-1].lower()
        found = _find_model_file(uri, base_dir, model_path)
        if found is None:
            if stock in STOCK_SKIPPED_MODELS:
                parent.remove(child)
                skipped.append(uri)
                continue
            searched = ", ".join(str(d) for d in model_path) or "no model path given"
            raise SdfError(f"<include> {uri!r}: model not found (searched: {searched})")
        if depth >= _MAX_INCLUDE_DEPTH:
            raise SdfError(f"<include> {uri!r}: includes nested deeper than {_MAX_INCLUDE_DEPTH}")
        model = _parse_xml(found).find("model")
        if model is None:
            raise SdfError(f"{found}: no <model> element (included as {uri!r})")
        model = copy.deepcopy(model)
        for tag in ("name", "static"):
            text = child.findtext(tag)
            if text is not None:
                if tag == "name":
                    model.set("name", text.strip())
                else:
                    for old in model.findall("static"):
                        model.remove(old)
                    ET.SubElement(model, "static").text = text.strip()
        pose = child.find("pose")
        if pose is not None:
            for old in model.findall("pose"):
                model.remove(old)
            model.insert(0, pose)
        _expand_includes(model, found.parent, model_path, skipped, depth + 1)
        parent.remove(child)
        parent.insert(index, model)


def _geometry(collision: ET.Element, name: str, T: np.ndarray) -> Solid | None:
    """The solid of one collision at world pose ``T``; None for a ground plane."""
    geometry = collision.find("geometry")
    shapes = [el for el in geometry] if geometry is not None else []
    if len(shapes) != 1:
        raise SdfError(f"collision {name}: expected one shape in <geometry>, found {len(shapes)}")
    shape = shapes[0]
    roll, pitch, yaw = rpy_from_matrix(T[:3, :3])
    pose = {"name": name, "center": tuple(float(v) for v in T[:3, 3]), "roll": roll, "pitch": pitch, "yaw": yaw}
    if shape.tag == "plane":
        return None
    if shape.tag == "box":
        size = _floats(shape.findtext("size"), 3, f"collision {name} <box><size>")
        return Box(size=(size[0], size[1], size[2]), **pose)
    if shape.tag == "cylinder":
        radius = _floats(shape.findtext("radius"), 1, f"collision {name} <cylinder><radius>")[0]
        length = _floats(shape.findtext("length"), 1, f"collision {name} <cylinder><length>")[0]
        return Cylinder(radius=radius, height=length, **pose)
    detail = f" ({(shape.findtext('uri') or '').strip()})" if shape.tag == "mesh" else ""
    raise SdfError(f"collision {name}: unsupported geometry <{shape.tag}>{detail}; only box and cylinder")


def _collect_model(model: ET.Element, T_parent_scope: np.ndarray, scope: _Scope, prefix: str, out: list[Solid]) -> int:
    """Append the solids of ``model`` (pose resolved in ``scope``); returns the ground planes skipped."""
    name = prefix + model.get("name", "model")
    if model.get("placement_frame"):
        raise SdfError(f"model {name}: placement_frame is not supported")
    T_model = T_parent_scope @ scope.pose_of(model)
    inner = _Scope(model, f"model {name}")
    planes = 0
    for link in model.findall("link"):
        T_link = T_model @ inner.pose_of(link)
        for collision in link.findall("collision"):
            cname = f"{name}/{link.get('name', 'link')}/{collision.get('name', 'collision')}"
            pose = collision.find("pose")
            relative_to = pose.get("relative_to") if pose is not None else None
            # a collision's relative_to names a frame of the model scope; default is its link
            base = T_model @ inner.frame(relative_to) if relative_to else T_link
            solid = _geometry(collision, cname, base @ _pose_matrix(pose, f"collision {cname}"))
            if solid is None:
                planes += 1
            else:
                out.append(solid)
    for nested in model.findall("model"):
        planes += _collect_model(nested, T_model, inner, f"{name}::", out)
    return planes


def parse_sdf(path: str | Path, model_path: Sequence[Path] | None = None) -> SdfWorld:
    """Import the collision boxes and cylinders of the first ``<world>`` in ``path`` (or a bare model)."""
    path = Path(path)
    root = _parse_xml(path)
    search = list(model_path) if model_path is not None else default_model_path()
    skipped: list[str] = []
    try:
        _expand_includes(root, path.parent, search, skipped)
        world = root.find("world")
        container = world if world is not None else root
        scope = _Scope(container, f"world {container.get('name', '')}")
        solids: list[Solid] = []
        planes = 0
        for model in container.findall("model"):
            planes += _collect_model(model, np.eye(4), scope, "", solids)
    except SdfError as error:
        raise SdfError(f"{path}: {error}") from None
    except ValueError as error:  # invalid sizes rejected by the solid models
        raise SdfError(f"{path}: {error}") from None
    name = container.get("name") or path.stem
    return SdfWorld(name=name, solids=tuple(solids), ground_planes=planes, skipped_includes=tuple(skipped))

"""Walking humanoids: ManiSkill's shipped Unitree G1, decimated once, animated kinematically.

The G1 meshes that ship with ``mani_skill`` total about 343k triangles in 43 links.
:func:`decimated_g1_urdf` simplifies every mesh once (quadric decimation through
``trimesh`` / ``fast_simplification``) toward a triangle budget, merges the links into the
12 rigid parts the gait moves, writes a visual-only URDF beside the merged meshes in a
cache directory, and returns its path; later calls reuse the cache. The cache key covers
the source files and the budget, so a new mani_skill version or budget makes a new entry.
The budget is a request: a few meshes (torso, ankles, palms) resist quadric decimation,
so the default budget of 12k ends at about 43k triangles (``provenance.json`` records the
counts). That matters little: on the CPU renderer a humanoid's cost is mostly per render
body, which the merge cuts from 43 to 12 (measured: 2 distractors went from 40 to 51
steps/s at 64 px, see ``benchmarks/bench_env.py``).

A :class:`Humanoid` is a kinematic articulation (root fixed, no collision shapes, no
gravity): the task sets its root pose and joint angles every control step. The gait is
a sine on hip pitch, knee, shoulder pitch and elbow, with its phase advanced by the
distance walked (one full cycle per ``stride_length`` metres), so a standing figure
does not walk in place and a fast one swings faster.
"""

from __future__ import annotations

import hashlib
import json
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

def _g1_source_dir() -> Path:
    import mani_skill

    return Path(mani_skill.__file__).resolve().parent / "assets" / "robots" / "g1_humanoid"


def default_cache_dir() -> Path:
    """``$CSTWM_CACHE_DIR`` if set, else ``~/.cache/cstwm_torchrl``."""
    env = os.environ.get("CSTWM_CACHE_DIR")
    return Path(env) if env else Path.home() / ".cache" / "cstwm_torchrl"


def decimated_g1_urdf(triangle_budget: int = 12000, cache_dir: str | os.PathLike | None = None) -> Path:
    """Path to a visual-only, merged G1 URDF decimated toward ``triangle_budget`` triangles.

    Args:
        triangle_budget: requested total triangles over all meshes after decimation (each
            mesh aims at its share of the original count, at least 64 triangles; see the
            module docstring for what is reached).
        cache_dir: where the decimated meshes are kept; default :func:`default_cache_dir`.

    Returns:
        Path of the URDF inside the cache entry.

    Example:
        >>> urdf = decimated_g1_urdf(12000)   # first call ~2 s, later calls read the cache
    """
    import trimesh

    if triangle_budget < 1000:
        raise ValueError(f"triangle_budget must be >= 1000, got {triangle_budget}")
    src = _g1_source_dir()
    urdf_src = src / "g1.urdf"
    key_data = urdf_src.read_bytes() + str(triangle_budget).encode() + b"v2-merged"
    for mesh in sorted((src / "meshes").glob("*")):
        key_data += mesh.name.encode() + str(mesh.stat().st_size).encode()
    key = hashlib.sha1(key_data).hexdigest()[:12]
    out = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    out = out / f"g1_decimated_{triangle_budget}_{key}"
    urdf_out = out / "g1_visual.urdf"
    if urdf_out.exists():
        return urdf_out

    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    (tmp / "meshes").mkdir(parents=True, exist_ok=True)
    root = ET.parse(urdf_src).getroot()
    names = {el.get("filename") for el in root.iter("mesh")}
    loaded = {name: trimesh.load(src / name, force="mesh") for name in names}
    total = sum(len(m.faces) for m in loaded.values())
    stats, simple = {}, {}
    for name, mesh in loaded.items():
        target = max(64, int(len(mesh.faces) * triangle_budget / total))
        simple[name] = mesh.simplify_quadric_decimation(face_count=target) if len(mesh.faces) > target else mesh
        stats[name] = [len(mesh.faces), len(simple[name].faces)]
    _write_merged_urdf(root, simple, tmp)
    (tmp / "provenance.json").write_text(json.dumps(
        {"source": str(urdf_src), "triangle_budget": triangle_budget,
         "triangles_before": total, "triangles_after": sum(v[1] for v in stats.values()),
         "meshes": stats}, indent=1))
    try:
        tmp.rename(out)  # atomic: concurrent processes either win or find the entry
    except OSError:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    return urdf_out


# Joints kept by the merged URDF: the gait's, and the torso's (so that shirt and trousers are
# separate rigid parts). Every other link is merged into the part it hangs from.
_KEPT_JOINTS = tuple(f"{side}_{j}_joint" for side in ("left", "right")
                     for j in ("hip_pitch", "knee", "ankle_pitch", "shoulder_pitch", "elbow_pitch")) + ("torso_joint",)


def _origin(el) -> np.ndarray:
    """4x4 transform of a URDF ``<origin>`` element (rpy: fixed-axis roll, pitch, yaw), identity if absent."""
    from trimesh.transformations import euler_matrix

    if el is None:
        return np.eye(4)
    xyz = [float(v) for v in el.get("xyz", "0 0 0").split()]
    rpy = [float(v) for v in el.get("rpy", "0 0 0").split()]
    m = euler_matrix(*rpy, axes="sxyz")
    m[:3, 3] = xyz
    return m


def _write_merged_urdf(root, meshes: dict, out: Path) -> None:
    """Write ``out/g1_visual.urdf``: the G1 with each rigid part (a link whose joint is in
    ``_KEPT_JOINTS``, or the root) carrying one mesh, the union of the (decimated) meshes of every
    link hanging from it through other joints, placed at zero joint angles.

    The gait moves only the kept joints, so the figure looks the same, while the renderer draws
    12 bodies instead of 44 per humanoid: on the CPU renderer the cost of a humanoid is mostly
    per body, not per triangle.
    """
    import trimesh
    from trimesh.transformations import euler_from_matrix

    joints = {j.find("child").get("link"): j for j in root.iter("joint")}
    links = {link.get("name"): link for link in root.iter("link")}

    def part_of(name):  # (part root link, transform part <- link at zero joint angles)
        transform = np.eye(4)
        while name in joints and joints[name].get("name") not in _KEPT_JOINTS:
            transform = _origin(joints[name].find("origin")) @ transform
            name = joints[name].find("parent").get("link")
        return name, transform

    parts: dict[str, list] = {}
    for name, link in links.items():
        part, transform = part_of(name)
        parts.setdefault(part, [])
        for visual in link.findall("visual"):
            mesh_el = visual.find("geometry/mesh")
            if mesh_el is not None:
                mesh = meshes[mesh_el.get("filename")].copy()
                mesh.apply_transform(transform @ _origin(visual.find("origin")))
                parts[part].append(mesh)
    robot = ET.Element("robot", name="g1_visual")
    for part, pieces in parts.items():
        link = ET.SubElement(robot, "link", name=part)
        if pieces:
            filename = f"meshes/{part}.obj"
            trimesh.util.concatenate(pieces).export(out / filename)
            visual = ET.SubElement(link, "visual")
            ET.SubElement(visual, "origin", xyz="0 0 0", rpy="0 0 0")
            ET.SubElement(ET.SubElement(visual, "geometry"), "mesh", filename=filename)
    for name in _KEPT_JOINTS:
        joint = next(j for j in root.iter("joint") if j.get("name") == name)
        parent, to_parent = part_of(joint.find("parent").get("link"))
        origin = to_parent @ _origin(joint.find("origin"))
        new = ET.SubElement(robot, "joint", name=name, type=joint.get("type"))
        ET.SubElement(new, "origin", xyz=" ".join(f"{v:.6g}" for v in origin[:3, 3]),
                      rpy=" ".join(f"{v:.6g}" for v in euler_from_matrix(origin, axes="sxyz")))
        ET.SubElement(new, "parent", link=parent)
        ET.SubElement(new, "child", link=joint.find("child").get("link"))
        for tag in ("axis", "limit"):
            if joint.find(tag) is not None:
                new.append(joint.find(tag))
    ET.ElementTree(robot).write(out / "g1_visual.urdf")


# Links coloured as "shirt" / "trousers" (by name).
_SHIRT_LINKS = ("torso", "shoulder", "elbow", "palm", "logo", "head")
_TROUSER_LINKS = ("pelvis", "hip", "knee", "ankle")


@dataclass(frozen=True)
class Gait:
    """Sine walking gait. Angles in radians, lengths in metres."""

    stride_length: float = 1.1     # metres walked per full gait cycle (two steps)
    hip_amplitude: float = 0.45
    knee_amplitude: float = 0.7
    shoulder_amplitude: float = 0.35
    elbow_bend: float = 0.6
    bob: float = 0.02              # pelvis rises this much at mid-stance
    pelvis_height: float = 0.755   # standing pelvis height with the knees slightly bent


class Humanoid:
    """One kinematic G1 in a ManiSkill scene.

    Args:
        scene: the ``ManiSkillScene`` to build into (during ``_load_scene``).
        urdf: path from :func:`decimated_g1_urdf`.
        name: unique actor name.
        shirt_rgb, trouser_rgb: colours in [0, 1]^3.
        gait: gait parameters.
    """

    def __init__(self, scene, urdf: Path, name: str, shirt_rgb, trouser_rgb, gait: Gait = Gait()):
        loader = scene.create_urdf_loader()
        loader.fix_root_link = True
        loader.name = name
        builder = loader.parse(str(urdf))["articulation_builders"][0]
        for link_builder in builder.link_builders:
            link_builder.collision_records = []
        builder.initial_pose = _parked_pose()
        self.articulation = builder.build(name=name)
        for link in self.articulation.links:
            for body in link._bodies:
                body.disable_gravity = True
        self.gait = gait
        names = [j.name for j in self.articulation.active_joints]
        self._dof = len(names)
        index = {n: i for i, n in enumerate(names)}
        self._joints = {k: index[k] for k in (
            "left_hip_pitch_joint", "right_hip_pitch_joint", "left_knee_joint", "right_knee_joint",
            "left_shoulder_pitch_joint", "right_shoulder_pitch_joint", "left_elbow_pitch_joint",
            "right_elbow_pitch_joint", "left_ankle_pitch_joint", "right_ankle_pitch_joint")}
        self.set_colors(shirt_rgb, trouser_rgb)

    @property
    def segmentation_ids(self) -> list[int]:
        """Per-scene ids of all links (the values the segmentation camera writes)."""
        return [link._objs[0].entity.per_scene_id for link in self.articulation.links]

    def set_colors(self, shirt_rgb, trouser_rgb) -> None:
        for link in self.articulation.links:
            lname = link.name
            rgb = None
            if any(k in lname for k in _SHIRT_LINKS):
                rgb = shirt_rgb
            elif any(k in lname for k in _TROUSER_LINKS):
                rgb = trouser_rgb
            if rgb is None:
                continue
            for obj in link._objs:
                render = obj.entity.find_component_by_type(_render_body_type())
                if render is None:
                    continue
                for shape in render.render_shapes:
                    for part in shape.parts:
                        part.material.set_base_color([float(c) for c in rgb] + [1.0])

    def joint_angles(self, phase: float) -> np.ndarray:
        """Joint positions [dof] of the gait at ``phase`` (radians)."""
        g = self.gait
        q = np.zeros(self._dof, dtype=np.float32)
        s = np.sin(phase)
        j = self._joints
        q[j["left_hip_pitch_joint"]] = -g.hip_amplitude * s
        q[j["right_hip_pitch_joint"]] = g.hip_amplitude * s
        # the knee bends while its leg swings forward
        q[j["left_knee_joint"]] = 0.15 + g.knee_amplitude * max(0.0, np.sin(phase + 0.6))
        q[j["right_knee_joint"]] = 0.15 + g.knee_amplitude * max(0.0, -np.sin(phase + 0.6))
        q[j["left_ankle_pitch_joint"]] = -0.1
        q[j["right_ankle_pitch_joint"]] = -0.1
        q[j["left_shoulder_pitch_joint"]] = g.shoulder_amplitude * s
        q[j["right_shoulder_pitch_joint"]] = -g.shoulder_amplitude * s
        q[j["left_elbow_pitch_joint"]] = g.elbow_bend
        q[j["right_elbow_pitch_joint"]] = g.elbow_bend
        return q

    def place(self, xy, yaw: float, phase: float) -> None:
        """Set the root pose (standing on the floor at ``xy``, facing ``yaw``) and the gait pose."""
        import sapien

        g = self.gait
        z = g.pelvis_height + g.bob * abs(np.cos(phase))
        quat = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
        self.articulation.set_root_pose(sapien.Pose([float(xy[0]), float(xy[1]), z], quat))
        self.articulation.set_qpos(self.joint_angles(phase)[None])


def _render_body_type():
    from sapien.render import RenderBodyComponent

    return RenderBodyComponent


def _parked_pose():
    import sapien

    return sapien.Pose([0.0, 0.0, -20.0])

"""The decimated, merged G1 asset (no simulator needed)."""

import json
import xml.etree.ElementTree as ET

import trimesh

from cstwm_envs.humanoid import _KEPT_JOINTS, decimated_g1_urdf


def test_merged_g1_keeps_the_gait_joints_and_is_decimated(tmp_path):
    urdf = decimated_g1_urdf(3000, cache_dir=tmp_path)
    root = ET.parse(urdf).getroot()
    joints = {j.get("name"): j for j in root.iter("joint")}
    links = [link.get("name") for link in root.iter("link")]
    assert set(joints) == set(_KEPT_JOINTS)          # every other joint was merged away
    assert len(links) == len(_KEPT_JOINTS) + 1       # one rigid part per kept joint, plus the pelvis
    children = {j.find("child").get("link") for j in joints.values()}
    assert set(links) - children == {"pelvis"}
    faces = sum(len(trimesh.load(urdf.parent / m.get("filename"), force="mesh").faces) for m in root.iter("mesh"))
    provenance = json.loads((urdf.parent / "provenance.json").read_text())
    assert faces == provenance["triangles_after"]    # the record says what was written
    # a budget, not a guarantee: some G1 meshes (torso, ankles, palms) resist quadric decimation
    assert faces < 0.15 * provenance["triangles_before"]
    # the cache is reused: the same path, nothing rebuilt
    assert decimated_g1_urdf(3000, cache_dir=tmp_path) == urdf

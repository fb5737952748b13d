#!/usr/bin/env python3
"""Render a lightspeed camera-sweep dataset with Blender Cycles (bpy 5.0.1, Python 3.11).

For every view of the sweep (key point x height x view angle) it writes two files:

* ``view_NNNNN.noisy.exr``: the low-spp render (default 1 spp) as one multilayer EXR (half float,
  ZIP) with the passes Combined, Depth, Normal, DiffCol, GlossCol, GlossDir, GlossInd,
  Denoising Albedo, Denoising Normal and, for the built-in scene, the Shader AOV ``Roughness``
  (the true material roughness); with ``--clean-aux N`` also a second view layer ``CleanAux``
  holding the same aux passes at N spp (anti-aliased, nearly noise-free: a rasteriser's
  G-buffer), rendered in the same Cycles call at its own sample count.
* ``view_NNNNN.ref.exr``: the reference render (default 512 spp): Combined (plus the AOV, which
  Blender writes whenever the view layer defines it).

and keeps ``manifest.csv`` (one row per finished view) up to date.

Sweep geometry (the published sweep: 35 points x 15 heights x 24 angles = 12,600 views):

* heights: ``--heights`` values spaced evenly (linspace, both ends included) from
  ``--height-min`` to ``--height-max`` metres above the ground under the key point
  (defaults 0.3 m .. 3.1 m, i.e. 0.2 m steps for 15 heights); with one height, ``--height-min``.
* angles: ``--angles`` yaw angles spaced evenly over the full circle, ``360/angles`` degrees
  apart starting at 0 deg (= looking along +Y), counter-clockwise seen from above; the camera
  pitch is ``--pitch`` degrees (default -5, slightly down), no roll.
* split: key points are shuffled with ``--seed`` and cut 60/20/20 (``--split``) into
  train/val/test *by point*, so that no viewpoint is in two splits.

Resumable and shardable: ``--shard K/N`` renders views whose index i has i % N == K-1; a view
whose two EXR files and metadata exist is skipped, every file is written to a temporary name and
renamed, so killing the process at any point is safe.

Run:  python3 dataset/render_cycles.py --out data/plaza --points 35 --heights 15 --angles 24
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import random
import re
import sys
import time

try:
    import bpy  # type: ignore
    from mathutils import Euler, Matrix, Vector  # type: ignore
except ImportError:  # pragma: no cover - reported to the user below
    bpy = None

NOISY_PASSES = [
    "Combined",
    "Depth",
    "Normal",
    "DiffCol",
    "GlossCol",
    "GlossDir",
    "GlossInd",
    "Denoising Albedo",
    "Denoising Normal",
]
MANIFEST_COLUMNS = (
    ["view", "scene", "family", "point", "height_index", "angle_index", "height_m", "yaw_deg",
     "pitch_deg", "split"]
    + [f"m{r}{c}" for r in range(4) for c in range(4)]
    + ["spp_noisy", "spp_ref", "spp_aux", "seconds_noisy", "seconds_ref", "noisy_file", "ref_file"]
)
# The view layer of the noisy file that holds the clean auxiliary passes (--clean-aux N): the
# same passes as the 1-spp layer, rendered at N samples per pixel. Its Combined (Blender
# writes one for every layer) is not an input: the colour is the 1-spp layer's.
CLEAN_AUX_LAYER = "CleanAux"
# families of many scenes, split by scene; the plaza and a user's .blend are one scene each
SCENE_FAMILIES = ("random", "structured")
# view ids of a family start here, so folders of both families merge without offsets
FAMILY_VIEW_BASE = {"random": 0, "structured": 10_000_000}
# --sequence: camera paths; their view ids start here per family (above every frame-corpus id,
# so a sequence folder merges with a frames folder), and their key point ids (one per path)
# from SEQUENCE_POINT_BASE
SEQUENCE_VIEW_BASE = {"random": 20_000_000, "structured": 30_000_000}
SEQUENCE_POINT_BASE = 1_000_000
# the manifest columns a sequence adds: its path id, the frame's index along it, and the
# horizontal field of view (reprojection needs the intrinsics beside the camera matrix)
SEQUENCE_COLUMNS = ["path", "frame", "fov_deg"]
# highest camera by default: the random family up to 3.1 m, the structured one robot (0.3 m) to
# eye height (1.7 m), as a robot or a person looks along a room or a street
FAMILY_HEIGHT_MAX = {"random": 3.1, "structured": 1.7}


def scene_record_name(family, scene_id):
    """The render record of one scene in .meta/ (build time, layout, light, exposure)."""
    return f"scene_{scene_id:05d}.json" if family == "random" else f"{family}_{scene_id:05d}.json"


def die(msg: str, code: int = 2) -> None:
    print(f"render_cycles.py: error: {msg}", file=sys.stderr)
    sys.exit(code)


def parse_args(argv):
    p = argparse.ArgumentParser(
        description="Render a camera-sweep denoising dataset (noisy + passes, reference) with Cycles.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", required=True, help="output folder (created); rerunning resumes")
    p.add_argument("--family", default="plaza",
                   help="built-in scene family: 'plaza' (one procedural plaza, deterministic from "
                        "--seed), 'random' (a new randomized scene per scene id: rooms, corridors, "
                        "courtyards, streets, terrain of random primitives; dataset/random_scenes.py) "
                        "or 'structured' (a new arranged scene per scene id: furnished rooms, "
                        "warehouses, shops, streets, parks, yards, forests; dataset/structured_scenes.py)")
    p.add_argument("--scenes", type=int, default=10,
                   help="scene families (random, structured): number of scenes (ids --scene-start .. --scene-start+N-1)")
    p.add_argument("--scene-start", type=int, default=0, help="scene families (random, structured): first scene id")
    p.add_argument("--scene-ids", default="",
                   help="scene families (random, structured): render exactly these scene ids (comma-separated) instead of "
                        "--scene-start/--scenes, e.g. a few held-out scenes for a sample")
    p.add_argument("--splits", default="train,val,test",
                   help="scene families (random, structured): render only the scenes whose split is in this comma-separated "
                        "list, e.g. 'train' for extra training scenes with --spp-ref-train")
    p.add_argument("--view-ids", default="",
                   help="plaza or --scene: render exactly these view ids of the sweep (comma-separated, "
                        "or @FILE: one id per line, or a manifest.csv / eval JSON naming view_NNNNN files), "
                        "e.g. only the test split of an earlier run")
    p.add_argument("--split-by", choices=["point", "scene"], default=None,
                   help="put whole key points ('point', the plaza's default) or whole scenes "
                        "('scene', the random and structured families' default) in one split")
    p.add_argument("--pitch-jitter", type=float, default=None,
                   help="scene families (random, structured): add U(-J, J) degrees to each view's pitch, and a random yaw "
                        "offset per key point (default 10; 0 for the plaza)")
    p.add_argument("--spp-ref-train", type=int, default=0,
                   help="samples per pixel of the reference for train-split views (0 = --spp-ref); "
                        "val and test always get --spp-ref")
    p.add_argument("--clean-aux", type=int, default=0, metavar="N",
                   help="also render the auxiliary passes (albedo, normal, depth, colour and glossy "
                        f"passes) at N samples per pixel into the noisy file, as view layer "
                        f"'{CLEAN_AUX_LAYER}' beside the 1-spp ones (0 = off); anti-aliased, "
                        "noise-free aux as a rasterising engine's G-buffer gives them")
    p.add_argument("--sequence", type=int, default=0, metavar="F",
                   help="scene families (random, structured): render camera paths of F frames each "
                        "instead of the sweep (0 = off): a smooth walk, side-step or pan from each key point "
                        "at 1 spp with a new sampler seed per frame, every camera checked to be in free "
                        "space; manifest rows carry path, frame and fov_deg, and the Depth pass and camera "
                        "matrix let a frame be reprojected into the next")
    p.add_argument("--paths", type=int, default=1,
                   help="with --sequence: camera paths per scene (at most 2, so each scene is the one the "
                        "frames corpus builds for the same seed and id)")
    p.add_argument("--scene", help="render this .blend instead of the built-in procedural plaza")
    p.add_argument("--points-file", help="CSV of key points x,y,z (ground position, metres); header optional")
    p.add_argument("--points", type=int, default=35, help="number of key points (ignored with --points-file); per scene, 2 unless given, with "
                        "--family random or structured")
    p.add_argument("--heights", type=int, default=15, help="camera heights per point (2 unless given with --family random or structured)")
    p.add_argument("--height-min", type=float, default=0.3, help="lowest camera height above ground (m)")
    p.add_argument("--height-max", type=float, default=3.1, help="highest camera height above ground (m); --family structured: 1.7 (eye height) unless given")
    p.add_argument("--angles", type=int, default=24, help="yaw angles per height, evenly over 360 deg (3 unless given with --family random or structured)")
    p.add_argument("--pitch", type=float, default=-5.0, help="camera pitch in degrees (negative = down)")
    p.add_argument("--fov", type=float, default=70.0, help="horizontal field of view in degrees")
    p.add_argument("--spp-noisy", type=int, default=1, help="samples per pixel of the noisy render")
    p.add_argument("--spp-ref", type=int, default=512, help="samples per pixel of the reference render")
    p.add_argument("--resolution", type=int, default=64, help="square image size in pixels")
    p.add_argument("--split", default="60/20/20", help="train/val/test percentages, by key point")
    p.add_argument("--seed", type=int, default=0, help="seed of the scene, the key points, the split and the sampler")
    p.add_argument("--shard", default="1/1", help="K/N: render only the K-th of N interleaved parts")
    p.add_argument("--threads", type=int, default=0, help="render threads (0 = all cores)")
    p.add_argument("--order", choices=["random", "sweep"], default="random",
                   help="render order: 'random' (seeded shuffle, so a partial run is an even subsample "
                        "of the whole sweep) or 'sweep' (point, height, angle)")
    p.add_argument("--max-views", type=int, default=0, help="stop after rendering this many new views (0 = no limit)")
    p.add_argument("--save-blend", help="also save the built scene as this .blend (for inspection)")
    args = p.parse_args(argv)

    if args.family not in ("plaza",) + SCENE_FAMILIES:
        die(f"--family must be 'plaza', 'random' or 'structured', got {args.family!r}")
    per_scene = args.family in SCENE_FAMILIES
    if args.scene and per_scene:
        die(f"--scene renders a user's .blend; it cannot be combined with --family {args.family}")
    if per_scene and "--height-max" not in argv:
        args.height_max = FAMILY_HEIGHT_MAX[args.family]
    if per_scene:
        # a budget should buy many scenes, not many views of few scenes
        for name, default in (("points", 2), ("heights", 2), ("angles", 3)):
            if f"--{name}" not in argv:
                setattr(args, name, default)
    if args.split_by is None:
        args.split_by = "scene" if per_scene else "point"
    if args.split_by == "scene" and not per_scene:
        die("--split-by scene needs --family random or structured (the plaza and a .blend are one scene each)")
    if args.split_by == "point" and per_scene:
        die(f"--family {args.family} is split by scene only: a held-out view of a training scene is not "
            "a held-out scene")
    if args.sequence < 0 or args.sequence == 1:
        die(f"--sequence must be 0 (off) or at least 2 frames per path, got {args.sequence}")
    if args.sequence and not per_scene:
        die("--sequence needs --family random or structured")
    if not 1 <= args.paths <= 2:
        die(f"--paths must be 1 or 2 (more would change the scene the family builds), got {args.paths}")
    if args.sequence:
        # one key point per path; its heights are the ones the path may keep
        args.points = args.paths
        if "--angles" not in argv:
            args.angles = 1
    if args.pitch_jitter is None:
        args.pitch_jitter = 10.0 if per_scene else 0.0
    if args.scene_start < 0:
        die(f"--scene-start must be >= 0, got {args.scene_start}")
    try:
        args.scene_id_list = sorted({int(v) for v in args.scene_ids.split(",")}) if args.scene_ids else None
        if args.scene_id_list and min(args.scene_id_list) < 0:
            raise ValueError
    except ValueError:
        die(f"--scene-ids must be comma-separated scene ids >= 0, got {args.scene_ids!r}")
    if args.scene_id_list and not per_scene:
        die("--scene-ids needs --family random or structured")
    args.view_id_list = parse_view_ids(args.view_ids) if args.view_ids else None
    if args.view_id_list is not None and per_scene:
        die(f"--view-ids is for the plaza or a --scene .blend; the {args.family} family takes --scene-ids")
    args.split_list = [v.strip() for v in args.splits.split(",") if v.strip()]
    if not args.split_list or any(v not in ("train", "val", "test") for v in args.split_list):
        die(f"--splits must be a comma-separated list of train, val, test; got {args.splits!r}")
    if set(args.split_list) != {"train", "val", "test"} and not per_scene:
        die("--splits needs --family random or structured (the plaza is split by key point)")
    if args.spp_ref_train < 0:
        die(f"--spp-ref-train must be >= 0, got {args.spp_ref_train}")
    if args.clean_aux < 0:
        die(f"--clean-aux must be >= 0 samples per pixel, got {args.clean_aux}")
    for name in ("points", "heights", "angles", "spp_noisy", "spp_ref", "resolution", "scenes"):
        if getattr(args, name) < 1:
            die(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        k, n = (int(v) for v in args.shard.split("/"))
        if not (1 <= k <= n):
            raise ValueError
        args.shard_k, args.shard_n = k, n
    except ValueError:
        die(f"--shard must be K/N with 1 <= K <= N, got {args.shard!r}")
    try:
        parts = [float(v) for v in args.split.split("/")]
        if len(parts) != 3 or min(parts) < 0 or sum(parts) <= 0:
            raise ValueError
        args.split_parts = [v / sum(parts) for v in parts]
    except ValueError:
        die(f"--split must be three non-negative numbers a/b/c, got {args.split!r}")
    if args.scene and not os.path.isfile(args.scene):
        die(f"{args.scene}: scene file not found")
    return args


def parse_view_ids(spec):
    """--view-ids: '1,2,3' or '@FILE'; a file holds one id per line, or names view_NNNNN files
    (a manifest.csv, an eval JSON), whose numbers are taken."""
    if spec.startswith("@"):
        path = spec[1:]
        try:
            with open(path) as f:
                text = f.read()
        except OSError as e:
            die(f"{path}: {e.strerror}")
        found = re.findall(r"view_(\d+)\.", text)
        if not found:
            found = [t for t in re.split(r"[\s,]+", text) if t]
        what = path
    else:
        found = [t for t in spec.split(",") if t.strip()]
        what = "--view-ids"
    try:
        ids = sorted({int(v) for v in found})
    except ValueError:
        die(f"{what}: view ids must be integers >= 0, got {found[:3]!r}...")
    if not ids or ids[0] < 0:
        die(f"{what}: no view ids >= 0 found")
    return ids


# ----------------------------------------------------------------------------------------------
# Built-in scene: a procedural plaza / street, deterministic from the seed.
# ----------------------------------------------------------------------------------------------


class SceneBuilder:
    """Builds 'the plaza': a street that opens into a square, lined with houses of varied
    facades, shop fronts with glass and glowing signs, a cafe terrace, trees, planters,
    lamp posts, bollards, a fountain and parked cars; sun + sky + local lights."""

    def __init__(self, seed: int):
        self.rng = random.Random(seed)
        self.materials = {}

    # -- materials ---------------------------------------------------------------------------
    def material(self, name, color, rough=0.5, metal=0.0, pattern=None, scale=5.0, color2=None,
                 rough_var=0.0, transmission=0.0, emission=None, strength=0.0, coat=0.0):
        """Principled BSDF with optional procedural pattern ('brick', 'noise', 'voronoi',
        'wave', 'checker'); roughness (after its texture) also goes to the Roughness AOV."""
        if name in self.materials:
            return self.materials[name]
        m = bpy.data.materials.new(name)
        m.use_nodes = True
        nt = m.node_tree
        nodes, links = nt.nodes, nt.links
        bsdf = nodes.get("Principled BSDF")
        bsdf.inputs["Metallic"].default_value = metal
        bsdf.inputs["Transmission Weight"].default_value = transmission
        bsdf.inputs["Coat Weight"].default_value = coat
        if transmission > 0:
            bsdf.inputs["IOR"].default_value = 1.45
        if emission is not None:
            bsdf.inputs["Emission Color"].default_value = (*emission, 1.0)
            bsdf.inputs["Emission Strength"].default_value = strength
        coord = nodes.new("ShaderNodeTexCoord")
        fac = None
        if pattern == "brick":
            t = nodes.new("ShaderNodeTexBrick")
            t.inputs["Scale"].default_value = scale
            t.inputs["Color1"].default_value = (*color, 1)
            t.inputs["Color2"].default_value = (*(color2 or [c * 0.7 for c in color]), 1)
            t.inputs["Mortar"].default_value = (0.55, 0.53, 0.5, 1)
            t.inputs["Mortar Size"].default_value = 0.015
            links.new(coord.outputs["Object"], t.inputs["Vector"])
            links.new(t.outputs["Color"], bsdf.inputs["Base Color"])
            fac = t.outputs["Fac"]
        elif pattern in ("noise", "voronoi", "wave", "checker"):
            kind = {"noise": "ShaderNodeTexNoise", "voronoi": "ShaderNodeTexVoronoi",
                    "wave": "ShaderNodeTexWave", "checker": "ShaderNodeTexChecker"}[pattern]
            t = nodes.new(kind)
            t.inputs["Scale"].default_value = scale
            links.new(coord.outputs["Object"], t.inputs["Vector"])
            out = t.outputs["Fac"] if "Fac" in t.outputs else t.outputs["Distance"]
            if pattern == "voronoi":
                out = t.outputs["Distance"]
            mix = nodes.new("ShaderNodeMix")
            mix.data_type = "RGBA"
            mix.inputs["A"].default_value = (*color, 1)
            mix.inputs["B"].default_value = (*(color2 or [c * 0.5 for c in color]), 1)
            links.new(out, mix.inputs["Factor"])
            links.new(mix.outputs["Result"], bsdf.inputs["Base Color"])
            fac = out
        else:
            bsdf.inputs["Base Color"].default_value = (*color, 1)
        rough_socket = None
        if fac is not None and rough_var > 0:
            mr = nodes.new("ShaderNodeMapRange")
            mr.inputs["To Min"].default_value = max(0.0, rough - rough_var)
            mr.inputs["To Max"].default_value = min(1.0, rough + rough_var)
            links.new(fac, mr.inputs["Value"])
            links.new(mr.outputs["Result"], bsdf.inputs["Roughness"])
            rough_socket = mr.outputs["Result"]
        else:
            bsdf.inputs["Roughness"].default_value = rough
        aov = nodes.new("ShaderNodeOutputAOV")
        aov.aov_name = "Roughness"
        if rough_socket is not None:
            links.new(rough_socket, aov.inputs["Value"])
        else:
            aov.inputs["Value"].default_value = rough
        self.materials[name] = m
        return m

    def random_facade(self, i):
        r = self.rng
        palette = [(0.62, 0.38, 0.27), (0.78, 0.7, 0.55), (0.55, 0.55, 0.58), (0.85, 0.8, 0.72),
                   (0.5, 0.28, 0.2), (0.72, 0.62, 0.45), (0.4, 0.45, 0.5), (0.9, 0.86, 0.78)]
        c = palette[r.randrange(len(palette))]
        pat = r.choice(["brick", "brick", "noise", "voronoi", "wave"])
        return self.material(f"facade{i}", c, rough=r.uniform(0.5, 0.9), pattern=pat,
                             scale=r.uniform(4, 12), rough_var=0.15)

    # -- geometry helpers ------------------------------------------------------------------------
    def obj(self, op, mat, loc, scale=(1, 1, 1), rot=(0, 0, 0), smooth=False, **kw):
        op(location=loc, rotation=rot, **kw)
        o = bpy.context.active_object
        o.scale = scale
        if mat is not None:
            o.data.materials.append(mat)
        if smooth:
            for poly in o.data.polygons:
                poly.use_smooth = True
        return o

    def box(self, mat, loc, size, rot=(0, 0, 0)):
        return self.obj(bpy.ops.mesh.primitive_cube_add, mat, loc,
                        scale=(size[0] / 2, size[1] / 2, size[2] / 2), rot=rot, size=1.0 * 2)

    def cyl(self, mat, loc, radius, depth, verts=16, rot=(0, 0, 0)):
        return self.obj(bpy.ops.mesh.primitive_cylinder_add, mat, loc, rot=rot, radius=radius,
                        depth=depth, vertices=verts, smooth=True)

    def sphere(self, mat, loc, radius, sub=2, scale=(1, 1, 1)):
        o = self.obj(bpy.ops.mesh.primitive_ico_sphere_add, mat, loc, radius=radius,
                     subdivisions=sub, smooth=True)
        o.scale = scale
        return o

    # -- the scene -------------------------------------------------------------------------------
    def build(self):
        r = self.rng
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        # Street along Y from -30 to 0, opening into a square (x,y in [-14,14]x[0,26]).
        cobble = self.material("cobble", (0.36, 0.34, 0.31), rough=0.75, pattern="voronoi",
                               scale=9.0, color2=(0.2, 0.19, 0.18), rough_var=0.2)
        asphalt = self.material("asphalt", (0.08, 0.08, 0.085), rough=0.85, pattern="noise",
                                scale=40.0, color2=(0.05, 0.05, 0.05), rough_var=0.1)
        curb = self.material("curb", (0.6, 0.6, 0.58), rough=0.6, pattern="noise", scale=20)
        self.box(cobble, (0, 0, -0.05), (80, 100, 0.1))
        self.box(asphalt, (0, -20, 0.005), (6, 30, 0.01))
        for sx in (-1, 1):
            self.box(curb, (sx * 3.15, -20, 0.06), (0.3, 30, 0.12))

        glass = self.material("glass", (0.9, 0.95, 1.0), rough=0.02, transmission=1.0)
        frame = self.material("frame", (0.08, 0.09, 0.1), rough=0.35, metal=1.0)
        roofm = self.material("roof", (0.45, 0.18, 0.12), rough=0.7, pattern="wave", scale=14,
                              color2=(0.3, 0.12, 0.08), rough_var=0.1)
        signs = [self.material(f"sign{i}", (0.1, 0.1, 0.1), rough=0.4,
                               emission=c, strength=6.0)
                 for i, c in enumerate([(1, 0.3, 0.1), (0.2, 0.6, 1), (1, 0.9, 0.4), (0.9, 0.2, 0.6)])]
        awnings = [self.material(f"awning{i}", c, rough=0.9, pattern="checker", scale=6,
                                 color2=(0.9, 0.9, 0.85))
                   for i, c in enumerate([(0.6, 0.05, 0.05), (0.05, 0.3, 0.1), (0.1, 0.15, 0.5)])]

        # Houses: a row on each side of the street, and around three sides of the square.
        fronts = []  # (x, y, facing-normal-x, facing-normal-y, width)
        y = -32.0
        while y < -1:
            w = r.uniform(4, 7)
            for sx in (-1, 1):
                fronts.append((sx * (3.3 + 3 + 0.5), y + w / 2, -sx, 0, w))
            y += w
        x = -6.3  # a row closing the far end of the street
        while x < 6.3:
            w = r.uniform(3.5, 5)
            fronts.append((x + w / 2, -32.5, 0, 1, w))
            x += w
        x = -14.0
        while x < 14:
            w = r.uniform(4, 7)
            fronts.append((x + w / 2, 26 + 3, 0, -1, w))
            x += w
        for sx in (-1, 1):
            y = 0.5
            while y < 26:
                w = r.uniform(4, 7)
                fronts.append((sx * (14 + 3), y + w / 2, -sx, 0, w))
                y += w
        for i, (fx, fy, nx, ny, w) in enumerate(fronts):
            self.house(i, fx, fy, nx, ny, w, glass, frame, roofm, signs, awnings)

        # Square: fountain, trees, benches, cafe terrace, lamps, bollards, cars.
        stone = self.material("stone", (0.7, 0.68, 0.62), rough=0.45, pattern="noise", scale=8,
                              rough_var=0.2)
        water = self.material("water", (0.8, 0.9, 1.0), rough=0.05, transmission=1.0)
        self.cyl(stone, (0, 13, 0.3), 2.6, 0.6, verts=32)
        self.cyl(water, (0, 13, 0.62), 2.3, 0.08, verts=32)
        self.cyl(stone, (0, 13, 1.2), 0.35, 1.6, verts=16)
        self.sphere(self.material("gold", (1.0, 0.76, 0.33), rough=0.15, metal=1.0), (0, 13, 2.2), 0.4)

        bark = self.material("bark", (0.25, 0.16, 0.1), rough=0.9, pattern="wave", scale=20,
                             rough_var=0.05)
        leaves = [self.material(f"leaves{i}", c, rough=0.6, pattern="voronoi", scale=12,
                                color2=[v * 0.5 for v in c], rough_var=0.2)
                  for i, c in enumerate([(0.1, 0.35, 0.08), (0.2, 0.4, 0.1), (0.35, 0.3, 0.05)])]
        for (tx, ty) in [(-9, 5), (9, 5), (-9, 20), (9, 20), (-5, 23), (5, 23)]:
            self.tree(tx + r.uniform(-0.5, 0.5), ty + r.uniform(-0.5, 0.5), bark, r.choice(leaves))
        for yy in range(-28, -2, 7):  # street trees on the pavement
            self.tree(-4.6, yy + r.uniform(-1, 1), bark, r.choice(leaves), size=0.7)

        wood = self.material("wood", (0.45, 0.28, 0.14), rough=0.55, pattern="wave", scale=6,
                             color2=(0.3, 0.17, 0.08), rough_var=0.15)
        iron = self.material("iron", (0.05, 0.05, 0.05), rough=0.5, metal=0.9)
        for (bx, by, rot) in [(-6, 9, 0), (6, 9, 0), (-6, 17, 0), (6, 17, 0), (0, 6.5, math.pi / 2)]:
            self.bench(bx, by, rot, wood, iron)

        cloth = [self.material(f"cloth{i}", c, rough=0.95, pattern="checker", scale=10,
                               color2=(0.95, 0.95, 0.9))
                 for i, c in enumerate([(0.7, 0.1, 0.1), (0.1, 0.2, 0.6)])]
        alu = self.material("alu", (0.9, 0.9, 0.92), rough=0.25, metal=1.0)
        for i in range(8):
            self.cafe_table(-11 + (i % 4) * 1.8, 2.5 + (i // 4) * 2.2, r.choice(cloth), alu)

        lamp_glow = self.material("lampglow", (1, 1, 1), rough=0.3, emission=(1.0, 0.8, 0.5), strength=25.0)
        for (lx, ly) in [(-4.2, -26), (4.2, -19), (-4.2, -12), (4.2, -5), (-12, 1), (12, 1),
                         (-12, 24), (12, 24), (-3, 13), (3, 13)]:
            self.lamp(lx, ly, iron, lamp_glow)

        for i, bx in enumerate(range(-10, 11, 2)):
            self.cyl(iron if i % 2 else alu, (bx, -0.6, 0.45), 0.1, 0.9, verts=12)

        paints = [self.material(f"paint{i}", c, rough=0.3, metal=0.6, coat=1.0)
                  for i, c in enumerate([(0.6, 0.02, 0.02), (0.02, 0.1, 0.5), (0.8, 0.8, 0.82), (0.05, 0.05, 0.05)])]
        tire = self.material("tire", (0.02, 0.02, 0.02), rough=0.9)
        for i, cy in enumerate([-27, -21, -14, -8]):
            self.car(1.5 if i % 2 else -1.5, cy, r.choice(paints), glass, tire)

        clay = self.material("clay", (0.6, 0.3, 0.18), rough=0.8, pattern="noise", scale=15, rough_var=0.1)
        for (px, py) in [(-13, 10), (13, 10), (-13, 16), (13, 16), (-2.5, 25), (2.5, 25)]:
            self.cyl(clay, (px, py, 0.35), 0.45, 0.7, verts=20)
            self.sphere(r.choice(leaves), (px, py, 0.95), 0.5, sub=2, scale=(1, 1, 0.8))

        # Market stall and crates add small-scale detail.
        for i in range(6):
            self.box(wood, (8 + (i % 3) * 0.7, 21 + (i // 3) * 0.7, 0.25 + 0.5 * (i % 2) * 0), (0.6, 0.6, 0.5),
                     rot=(0, 0, r.uniform(-0.3, 0.3)))
        self.box(awnings[0], (9, 19.5, 2.2), (3.2, 1.8, 0.05), rot=(0.2, 0, 0))

        self.lights(scene)
        return scene

    def house(self, i, fx, fy, nx, ny, w, glass, frame, roofm, signs, awnings):
        r = self.rng
        depth = 6.0
        h = r.choice([6.5, 8.0, 9.5, 11.0, 12.5])
        facade = self.random_facade(i)
        # centre the block behind its front face
        cx, cy = fx - nx * depth / 2, fy - ny * depth / 2
        rotz = math.atan2(ny, nx) - math.pi / 2  # local -y = front, local x along facade
        o = self.box(facade, (cx, cy, h / 2), (w - 0.15, depth, h), rot=(0, 0, rotz))
        # a pitched roof: a triangular prism (3-vertex cylinder) along the facade, apex up
        rf = self.cyl(roofm, (cx, cy, h + 0.6), 1.0, w - 0.1, verts=3, rot=(0, -math.pi / 2, rotz))
        rf.scale = (1.2, depth / 2 * 1.1, 1.0)
        # windows: inset glass panes with metal frames on every floor
        fwd = Vector((nx, ny, 0))
        side = Vector((-ny, nx, 0)) * -1
        floors = int((h - 1.5) // 3)
        ncol = max(1, int(w // 1.8))
        for f in range(floors + 1):
            z = 1.6 + f * 3.0 if f else 1.3
            for c in range(ncol):
                off = (c - (ncol - 1) / 2) * (w / ncol)
                p = Vector((fx, fy, 0)) + side * off + fwd * 0.02
                if f == 0 and c == ncol // 2:
                    # shop door / display window with a glowing sign above
                    self.box(glass, (p.x, p.y, 1.25), (1.4, 0.06, 2.3), rot=(0, 0, rotz))
                    self.box(frame, (p.x + fwd.x * 0.01, p.y + fwd.y * 0.01, 2.45), (1.6, 0.08, 0.12), rot=(0, 0, rotz))
                    if r.random() < 0.6:
                        s = r.choice(signs)
                        self.box(s, (p.x + fwd.x * 0.08, p.y + fwd.y * 0.08, 2.85), (1.4, 0.08, 0.4), rot=(0, 0, rotz))
                    if r.random() < 0.5:
                        a = r.choice(awnings)
                        self.box(a, (p.x + fwd.x * 0.7, p.y + fwd.y * 0.7, 3.2), (2.0, 1.4, 0.04),
                                 rot=(0, 0, rotz))
                    continue
                if f == 0:
                    z = 1.5
                self.box(glass, (p.x, p.y, z), (0.8, 0.06, 1.3), rot=(0, 0, rotz))
                self.box(frame, (p.x + fwd.x * 0.01, p.y + fwd.y * 0.01, z - 0.7), (1.0, 0.12, 0.08), rot=(0, 0, rotz))
                if r.random() < 0.3:  # a balcony rail
                    self.box(frame, (p.x + fwd.x * 0.4, p.y + fwd.y * 0.4, z - 0.2), (1.1, 0.05, 0.05), rot=(0, 0, rotz))
        return o

    def tree(self, x, y, bark, leaves, size=1.0):
        r = self.rng
        self.cyl(bark, (x, y, 1.5 * size), 0.15 * size, 3.0 * size, verts=10)
        for k in range(5):
            self.sphere(leaves, (x + r.uniform(-0.8, 0.8) * size, y + r.uniform(-0.8, 0.8) * size,
                                 (3.2 + r.uniform(-0.4, 0.8)) * size),
                        r.uniform(0.8, 1.3) * size, sub=2, scale=(1, 1, r.uniform(0.7, 1.0)))

    def bench(self, x, y, rot, wood, iron):
        c, s = math.cos(rot), math.sin(rot)
        for k in range(3):
            self.box(wood, (x - s * (k - 1) * 0.15, y + c * (k - 1) * 0.15, 0.45), (1.8, 0.12, 0.05), rot=(0, 0, rot))
        self.box(wood, (x - s * 0.28, y + c * 0.28, 0.75), (1.8, 0.05, 0.35), rot=(0, 0, rot))
        for e in (-0.8, 0.8):
            self.box(iron, (x + c * e, y + s * e, 0.22), (0.06, 0.5, 0.44), rot=(0, 0, rot))

    def cafe_table(self, x, y, cloth, alu):
        self.cyl(cloth, (x, y, 0.74), 0.4, 0.03, verts=20)
        self.cyl(alu, (x, y, 0.37), 0.03, 0.74, verts=8)
        for a in (0, math.pi):
            cx, cy = x + 0.6 * math.cos(a), y + 0.6 * math.sin(a)
            self.box(alu, (cx, cy, 0.45), (0.4, 0.4, 0.03))
            self.box(alu, (cx + 0.2 * math.cos(a), cy, 0.7), (0.03, 0.4, 0.5))
            self.cyl(alu, (cx, cy, 0.22), 0.02, 0.45, verts=6)

    def lamp(self, x, y, iron, glow):
        self.cyl(iron, (x, y, 2.0), 0.06, 4.0, verts=10)
        self.sphere(glow, (x, y, 4.1), 0.22, sub=2)
        bpy.ops.object.light_add(type="POINT", location=(x, y, 3.8))
        li = bpy.context.active_object
        li.data.energy = 250.0
        li.data.color = (1.0, 0.8, 0.55)
        li.data.shadow_soft_size = 0.2

    def car(self, x, y, paint, glass, tire):
        self.box(paint, (x, y, 0.65), (1.7, 4.2, 0.7))
        self.box(glass, (x, y - 0.2, 1.25), (1.5, 2.2, 0.55))
        self.box(paint, (x, y - 0.2, 1.55), (1.52, 2.0, 0.06))
        for dx in (-0.8, 0.8):
            for dy in (-1.3, 1.3):
                self.cyl(tire, (x + dx, y + dy, 0.33), 0.33, 0.22, verts=16, rot=(0, math.pi / 2, 0))

    def lights(self, scene):
        world = bpy.data.worlds.new("sky")
        world.use_nodes = True
        scene.world = world
        nt = world.node_tree
        bg = nt.nodes.get("Background")
        sky = nt.nodes.new("ShaderNodeTexSky")
        types = [e.identifier for e in sky.bl_rna.properties["sky_type"].enum_items]
        for t in ("MULTIPLE_SCATTERING", "SINGLE_SCATTERING", "NISHITA", "HOSEK_WILKIE"):
            if t in types:
                sky.sky_type = t
                break
        sun_elev = math.radians(self.rng.uniform(28, 40))
        sun_rot = math.radians(self.rng.uniform(20, 70))
        if hasattr(sky, "sun_elevation"):
            sky.sun_elevation = sun_elev
            sky.sun_rotation = sun_rot
        nt.links.new(sky.outputs["Color"], bg.inputs["Color"])
        bg.inputs["Strength"].default_value = 0.12
        bpy.ops.object.light_add(type="SUN", location=(0, 0, 20))
        sun = bpy.context.active_object
        sun.data.energy = 2.0
        sun.data.angle = math.radians(1.5)
        sun.data.color = (1.0, 0.95, 0.85)
        # point the sun along the sky's sun direction
        d = Vector((math.cos(sun_elev) * math.sin(sun_rot), -math.cos(sun_elev) * math.cos(sun_rot),
                    math.sin(sun_elev)))
        sun.rotation_euler = (-d).to_track_quat("-Z", "Y").to_euler()

    def key_points(self):
        """Key points of the built-in scene: along the street and around the square, on open
        ground (clear of the fountain, trees, benches and cars)."""
        pts = []
        for yy in (-29, -25, -21, -17, -13, -9, -5):
            pts.append((0.0 if yy % 2 else 0.3, float(yy), 0.0))
            pts.append((-3.8, yy + 1.5, 0.0))
        for (x, y) in [(-8, 1), (-4, 3), (0, 2), (4, 3), (8, 1.5), (-11.5, 7), (-3.5, 8), (3.5, 8),
                       (11, 7), (-11, 13), (-5, 13), (5, 13), (11, 13), (-11, 19), (-3.5, 18),
                       (3.5, 18), (11, 19.5), (-7, 24), (0, 22), (6.5, 24.5), (-13, 4.5)]:
            pts.append((float(x), float(y), 0.0))
        return pts


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------


def sample_points(scene, n, rng):
    """Key points for a user's scene: uniform in the XY bounds of its meshes, on the lowest
    surface below, with open sky above and >= 1 m clearance horizontally at 1 m height."""
    deps = bpy.context.evaluated_depsgraph_get()
    lo = Vector((math.inf,) * 3)
    hi = Vector((-math.inf,) * 3)
    for o in scene.objects:
        if o.type != "MESH":
            continue
        for c in o.bound_box:
            w = o.matrix_world @ Vector(c)
            lo = Vector(map(min, lo, w))
            hi = Vector(map(max, hi, w))
    if not math.isfinite(lo.x):
        die("the scene has no mesh objects to place key points in")
    pts, tries = [], 0
    while len(pts) < n and tries < 20000:
        tries += 1
        x = rng.uniform(lo.x + 0.1 * (hi.x - lo.x), hi.x - 0.1 * (hi.x - lo.x))
        y = rng.uniform(lo.y + 0.1 * (hi.y - lo.y), hi.y - 0.1 * (hi.y - lo.y))
        origin, ground = Vector((x, y, hi.z + 1)), None
        for _ in range(64):  # walk down through every surface to the lowest one
            hit, loc, nrm, *_ = scene.ray_cast(deps, origin, Vector((0, 0, -1)))
            if not hit:
                break
            ground = loc
            origin = loc - Vector((0, 0, 1e-3))
        if ground is None:
            continue
        up, *_ = scene.ray_cast(deps, ground + Vector((0, 0, 0.2)), Vector((0, 0, 1)))
        if up:
            continue
        probe = ground + Vector((0, 0, 1.0))
        clear = True
        for k in range(8):
            a = k * math.pi / 4
            hit, loc, *_ = scene.ray_cast(deps, probe, Vector((math.cos(a), math.sin(a), 0)), distance=1.0)
            if hit:
                clear = False
                break
        if clear:
            pts.append((ground.x, ground.y, ground.z))
    if len(pts) < n:
        die(f"found only {len(pts)} of {n} open key points in the scene; give --points-file")
    return pts


def read_points_file(path):
    pts = []
    try:
        with open(path, newline="") as f:
            for lineno, row in enumerate(csv.reader(f), 1):
                if not row or row[0].strip().startswith("#"):
                    continue
                try:
                    x, y, z = (float(v) for v in row[:3])
                except ValueError:
                    if lineno == 1:
                        continue  # header
                    die(f"{path}:{lineno}: expected x,y,z numbers, got {row!r}")
                pts.append((x, y, z))
    except OSError as e:
        die(f"{path}: {e.strerror}")
    if not pts:
        die(f"{path}: no key points")
    return pts


def split_points(n_points, parts, seed):
    order = list(range(n_points))
    random.Random(seed * 7919 + 17).shuffle(order)
    n_train = round(parts[0] * n_points)
    n_val = round(parts[1] * n_points)
    if parts[2] > 0 and n_train + n_val >= n_points and n_points >= 2:
        n_train = n_points - n_val - 1 if n_val > 0 else n_points - 1
    split = {}
    for rank, p in enumerate(order):
        split[p] = "train" if rank < n_train else ("val" if rank < n_train + n_val else "test")
    return split


def sweep(args, points):
    """All views in a fixed order: point-major, then height, then angle."""
    heights = ([args.height_min] if args.heights == 1 else
               [args.height_min + i * (args.height_max - args.height_min) / (args.heights - 1)
                for i in range(args.heights)])
    split = split_points(len(points), args.split_parts, args.seed)
    views = []
    for p, (px, py, pz) in enumerate(points):
        for hi, h in enumerate(heights):
            for ai in range(args.angles):
                yaw = ai * 360.0 / args.angles
                views.append(dict(view=len(views), point=p, height_index=hi, angle_index=ai,
                                  height_m=h, yaw_deg=yaw, pitch_deg=args.pitch,
                                  split=split[p], pos=(px, py, pz + h)))
    return views


def setup_render(scene, args):
    scene.render.engine = "CYCLES"
    cy = scene.cycles
    cy.device = "CPU"
    cy.use_denoising = False
    cy.use_adaptive_sampling = False  # exactly N samples per pixel, as the dataset claims
    cy.use_animated_seed = False
    # Light paths as in a production preset: 6 bounces in all, 3 diffuse / 3 glossy, no
    # caustics (they are noise no denoiser can resolve at 1 spp, and they double the render time).
    cy.max_bounces = 6
    cy.diffuse_bounces = 3
    cy.glossy_bounces = 3
    cy.transmission_bounces = 6
    cy.transparent_max_bounces = 8
    cy.caustics_reflective = False
    cy.caustics_refractive = False
    cy.sample_clamp_indirect = 0.0  # keep fireflies: the reader sanitises and counts them
    scene.render.resolution_x = args.resolution
    scene.render.resolution_y = args.resolution
    scene.render.resolution_percentage = 100
    scene.render.use_persistent_data = True
    if args.threads > 0:
        scene.render.threads_mode = "FIXED"
        scene.render.threads = args.threads
    im = scene.render.image_settings
    try:
        im.media_type = "MULTI_LAYER_IMAGE"
    except (AttributeError, TypeError):
        pass
    im.file_format = "OPEN_EXR_MULTILAYER"
    im.color_depth = "16"
    im.exr_codec = "ZIP"
    scene.render.use_file_extension = False
    vl = scene.view_layers[0]
    layers = [vl]
    if args.clean_aux:
        # Cycles renders each view layer at its own sample count ("use layer samples"), so one
        # render writes the 1-spp layer and the N-spp aux layer into one file.
        aux = scene.view_layers.get(CLEAN_AUX_LAYER) or scene.view_layers.new(CLEAN_AUX_LAYER)
        aux.samples = args.clean_aux
        scene.cycles.use_layer_samples = "USE"
        layers.append(aux)
    for layer in layers:
        if "Roughness" not in [a.name for a in layer.aovs] and args.builtin:
            a = layer.aovs.add()
            a.name = "Roughness"
            a.type = "VALUE"
    return layers


def set_passes(layers, noisy: bool):
    """The noisy render writes the aux passes (on every layer); the reference and the probes
    write only Combined, of the 1-spp layer (the clean-aux layer is switched off)."""
    for i, vl in enumerate(layers):
        if i > 0:
            vl.use = noisy
            vl.use_pass_combined = False
        else:
            vl.use_pass_combined = True
        for name in ("use_pass_z", "use_pass_normal", "use_pass_diffuse_color", "use_pass_glossy_color",
                     "use_pass_glossy_direct", "use_pass_glossy_indirect"):
            setattr(vl, name, noisy)
        vl.cycles.denoising_store_passes = noisy


def camera(scene, args):
    cam_data = bpy.data.cameras.new("sweep")
    cam_data.sensor_fit = "HORIZONTAL"
    cam_data.angle = math.radians(args.fov)
    cam_data.clip_start = 0.05
    cam_data.clip_end = 500.0
    cam = bpy.data.objects.new("sweep", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    return cam


def place(cam, v):
    cam.location = v["pos"]
    # Blender cameras look along local -Z; rotation X=90deg looks along +Y.
    cam.rotation_euler = Euler((math.radians(90.0 + v["pitch_deg"]), 0.0, math.radians(v["yaw_deg"])), "XYZ")
    bpy.context.view_layer.update()


def render_to(scene, path, spp, seed):
    scene.cycles.samples = spp
    scene.cycles.seed = seed
    tmp = path + ".tmp"
    scene.render.filepath = tmp
    t0 = time.time()
    bpy.ops.render.render(write_still=True)
    secs = time.time() - t0
    if not os.path.exists(tmp):
        die(f"Blender did not write {tmp}", 1)
    os.replace(tmp, path)
    return secs


def write_manifest(out_dir, meta_dir):
    rows = []
    for name in sorted(os.listdir(meta_dir)):
        if name.startswith("view_") and name.endswith(".json"):
            with open(os.path.join(meta_dir, name)) as f:
                rows.append(json.load(f))
    rows.sort(key=lambda r: r["view"])
    tmp = os.path.join(out_dir, f"manifest.csv.{os.getpid()}.tmp")
    # a folder of sequences adds their columns; a frames folder's manifest keeps its layout
    columns = MANIFEST_COLUMNS + (SEQUENCE_COLUMNS if any("path" in r for r in rows) else [])
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            r.setdefault("scene", 0)
            r.setdefault("family", "plaza")
            r.setdefault("spp_aux", 0)
            w.writerow({k: r.get(k, "") for k in columns})
    os.replace(tmp, os.path.join(out_dir, "manifest.csv"))
    return len(rows)


def fmt_time(s):
    s = int(s)
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def scene_split(scene_id, parts, seed):
    """The split of a random-family scene: scene ids come in blocks of 10 and each block is cut
    by the percentages in a seeded order, so any prefix of the corpus is split evenly and a
    scene's split never depends on how many scenes are rendered."""
    block, rank = divmod(scene_id, 10)
    return split_points(10, parts, seed * 1009 + block * 7 + 3)[rank]


def random_views(args, scene_id, points):
    """The views of one scene of a scene family (random, structured). Ids are
    FAMILY_VIEW_BASE + scene_id * V + local index (V views per scene), so they are fixed before
    the scene is built, and the two families' ids never meet (their folders merge without
    offsets); key point ids are global within the family (scene_id * points + p). Each point
    gets a random yaw offset and each view a pitch jitter."""
    key = "views" if args.family == "random" else f"views-{args.family}"
    rng = random.Random(f"{key}:{args.seed}:{scene_id}")
    base = FAMILY_VIEW_BASE[args.family]
    per_scene = args.points * args.heights * args.angles
    split = scene_split(scene_id, args.split_parts, args.seed)
    views = []
    for p, (px, py, pz, hs) in enumerate(points):
        yaw0 = rng.uniform(0, 360.0 / args.angles)
        for hi, h in enumerate(hs):
            for ai in range(args.angles):
                local = (p * args.heights + hi) * args.angles + ai
                views.append(dict(view=base + scene_id * per_scene + local, scene=scene_id, family=args.family,
                                  point=scene_id * args.points + p, height_index=hi, angle_index=ai,
                                  height_m=h, yaw_deg=(yaw0 + ai * 360.0 / args.angles) % 360.0,
                                  pitch_deg=round(args.pitch + rng.uniform(-args.pitch_jitter, args.pitch_jitter), 4),
                                  split=split, pos=(px, py, pz + h)))
    return views


def sequence_views(args, scene_id, points, builder, deps):
    """The frames of each camera path of one scene (one path per key point): a walk forward
    (0.04-0.10 m a frame, turning up to 1.5 deg a frame), a side-step (0.03-0.06 m a frame
    sideways, looking ahead) or a pan on the spot (1-3 deg a frame), at one of the point's
    checked heights, pitch fixed per path. Every frame's camera is ray-checked to be in free
    space (builder.clear); a walk or side-step that would leave it is redrawn with another
    heading (8 tries), then the path becomes a pan, which stays on the checked point. Ids:
    SEQUENCE_VIEW_BASE + (scene_id * paths + path) * F + frame."""
    rng = random.Random(f"path-{args.family}:{args.seed}:{scene_id}")
    base = SEQUENCE_VIEW_BASE[args.family]
    n = args.sequence
    split = scene_split(scene_id, args.split_parts, args.seed)
    views = []
    for k, (px, py, pz, hs) in enumerate(points):
        h = hs[rng.randrange(len(hs))]
        pitch = round(args.pitch + rng.uniform(-args.pitch_jitter, args.pitch_jitter), 4)
        frames = None
        kind = rng.choices(["walk", "side", "pan"], [50, 25, 25])[0]
        for _ in range(8 if kind != "pan" else 0):
            yaw0 = rng.uniform(0, 360)
            if kind == "walk":
                speed, turn, side = rng.uniform(0.04, 0.10), rng.uniform(-1.5, 1.5), 0.0
            else:
                speed, turn, side = 0.0, 0.0, rng.choice([-1, 1]) * rng.uniform(0.03, 0.06)
            cand, x, y = [], px, py
            for f in range(n):
                yaw = yaw0 + turn * f
                cand.append((x, y, yaw))
                a = math.radians(yaw)
                fwd, right = (-math.sin(a), math.cos(a)), (math.cos(a), math.sin(a))
                x += speed * fwd[0] + side * right[0]
                y += speed * fwd[1] + side * right[1]
            if all(builder.clear(deps, Vector((cx, cy, pz + h))) for (cx, cy, _) in cand):
                frames = cand
                break
        if frames is None:
            kind = "pan"
            yaw0, turn = rng.uniform(0, 360), rng.choice([-1, 1]) * rng.uniform(1.0, 3.0)
            frames = [(px, py, yaw0 + turn * f) for f in range(n)]
        path = SEQUENCE_POINT_BASE + scene_id * args.paths + k
        for f, (cx, cy, yaw) in enumerate(frames):
            views.append(dict(view=base + (scene_id * args.paths + k) * n + f, scene=scene_id,
                              family=args.family, point=path, height_index=0, angle_index=f,
                              height_m=h, yaw_deg=yaw % 360.0, pitch_deg=pitch, split=split,
                              pos=(cx, cy, pz + h), path=path, frame=f, motion=kind))
    return views


class Renderer:
    """Renders views into one output folder: two EXRs and a metadata file per view, each written
    under a temporary name and renamed; the manifest is rebuilt from the metadata."""

    def __init__(self, args, scene):
        self.args = args
        self.meta_dir = os.path.join(args.out, ".meta")
        os.makedirs(self.meta_dir, exist_ok=True)
        self.scene = scene
        self.layers = setup_render(scene, args)
        self.cam = camera(scene, args)
        self.done = 0
        self.t_start = time.time()

    def paths(self, view):
        stem = os.path.join(self.args.out, f"view_{view:05d}")
        return stem + ".noisy.exr", stem + ".ref.exr", os.path.join(self.meta_dir, f"view_{view:05d}.json")

    def finished(self, view):
        return all(os.path.exists(p) for p in self.paths(view))

    def warm_up(self, v):
        """One throw-away 8x8 render at the reference's sample count before the first view.
        Measured on the plaza (2026-12-16): the first noisy frame a process rendered differed
        in its sampled passes from the same view rendered after a 512-spp reference (every
        later view was bit-identical), so a resumed or --view-ids run did not reproduce an
        uninterrupted one; after this render (0.4 s) view 1857 rendered first is bit-identical
        to the original mid-run render. (Presumably Cycles keeps sampling-pattern state sized
        by the largest sample count between renders, with persistent data on; not verified.)"""
        scratch = os.path.join(self.meta_dir, f"warmup.{os.getpid()}.exr")
        place(self.cam, v)
        res = self.scene.render.resolution_x
        self.scene.render.resolution_x = self.scene.render.resolution_y = 8
        set_passes(self.layers, False)
        try:
            render_to(self.scene, scratch, max(self.args.spp_ref, self.args.spp_ref_train), 1)
        finally:
            self.scene.render.resolution_x = self.scene.render.resolution_y = res
            if os.path.exists(scratch):
                os.remove(scratch)

    def render(self, v, total):
        args = self.args
        noisy_p, ref_p, meta_p = self.paths(v["view"])
        place(self.cam, v)
        mw = self.cam.matrix_world
        spp_ref = args.spp_ref_train if (args.spp_ref_train and v["split"] == "train") else args.spp_ref
        set_passes(self.layers, True)
        s_noisy = render_to(self.scene, noisy_p, args.spp_noisy, (args.seed * 100003 + v["view"] * 2) % 2**31)
        set_passes(self.layers, False)
        s_ref = render_to(self.scene, ref_p, spp_ref, (args.seed * 100003 + v["view"] * 2 + 1) % 2**31)
        row = {k: v[k] for k in ("view", "scene", "family", "point", "height_index", "angle_index", "split")}
        row.update(height_m=round(v["height_m"], 6), yaw_deg=round(v["yaw_deg"], 6), pitch_deg=v["pitch_deg"])
        if "path" in v:
            row.update(path=v["path"], frame=v["frame"], fov_deg=args.fov)
        for r_ in range(4):
            for c_ in range(4):
                row[f"m{r_}{c_}"] = round(mw[r_][c_], 6)
        row.update(spp_noisy=args.spp_noisy, spp_ref=spp_ref, spp_aux=args.clean_aux, seconds_noisy=round(s_noisy, 3),
                   seconds_ref=round(s_ref, 3), noisy_file=os.path.basename(noisy_p),
                   ref_file=os.path.basename(ref_p))
        with open(meta_p + ".tmp", "w") as f:
            json.dump(row, f)
        os.replace(meta_p + ".tmp", meta_p)
        self.done += 1
        el = time.time() - self.t_start
        eta = el / self.done * (total - self.done)
        scene = f"scene {v['scene']} " if v["family"] in SCENE_FAMILIES else ""
        print(f"[{self.done}/{total}] {scene}view {v['view']} ({v['split']}) noisy {s_noisy:.2f}s "
              f"ref {s_ref:.2f}s | {el / self.done:.2f}s/view, ETA {fmt_time(eta)}", flush=True)
        if self.done % 25 == 0:
            write_manifest(args.out, self.meta_dir)


def auto_exposure(rend, views, target):
    """Set Cycles' film exposure so that the 75th percentile of the luminance of a quick probe
    (32x32, 16 spp, one view per key point) is `target` (the median left night scenes, whose
    median pixel is near black, at 100x and more, blowing out every lamp-lit surface). Film exposure scales the radiance passes (Combined,
    Glossy Direct / Indirect) and not the colour passes, so albedo stays the material's.
    Without it a random scene's brightness spans ~10 stops (a blown-out overcast corridor, a
    pitch-black night courtyard). Returns (exposure, probe median)."""
    import numpy as np

    scene, im = rend.scene, rend.scene.render.image_settings
    res = scene.render.resolution_x
    scene.cycles.film_exposure = 1.0
    scene.render.resolution_x = scene.render.resolution_y = 32
    set_passes(rend.layers, False)
    im.media_type = "IMAGE"
    im.file_format = "OPEN_EXR"
    im.color_depth = "32"
    lum = []
    probe = os.path.join(rend.meta_dir, f"probe.{os.getpid()}.exr")
    try:
        for v in views:
            place(rend.cam, v)
            render_to(scene, probe, 16, 12345)
            img = bpy.data.images.load(probe)
            px = np.empty(len(img.pixels), dtype=np.float32)
            img.pixels.foreach_get(px)
            bpy.data.images.remove(img)
            rgb = np.nan_to_num(px.reshape(-1, 4)[:, :3], nan=0.0, posinf=256.0).clip(0, 256)
            lum.append(rgb @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32))
    finally:
        if os.path.exists(probe):
            os.remove(probe)
        scene.render.resolution_x = scene.render.resolution_y = res
        im.media_type = "MULTI_LAYER_IMAGE"
        im.file_format = "OPEN_EXR_MULTILAYER"
        im.color_depth = "16"
        im.exr_codec = "ZIP"
    lum = np.concatenate(lum)
    med = float(np.percentile(lum, 75))
    level = med if med > 1e-6 else float(lum.mean())
    exposure = 1.0 if level <= 1e-6 else min(256.0, max(1 / 256.0, target / level))
    scene.cycles.film_exposure = exposure
    return exposure, med


def main_random(args):
    """--family random or structured: scene by scene, each built from scratch, its views
    rendered, then cleared. Shards take whole scenes (scene_id % N == K-1), so no scene is built
    twice."""
    import random_scenes  # beside this script

    if args.family == "structured":
        import structured_scenes

        builder = structured_scenes.StructuredScene
    else:
        builder = random_scenes.RandomScene

    scene = bpy.context.scene
    random_scenes.clear_scene(scene)
    rend = Renderer(args, scene)
    per_scene = args.paths * args.sequence if args.sequence else args.points * args.heights * args.angles
    wanted = args.scene_id_list or range(args.scene_start, args.scene_start + args.scenes)
    ids = [s for s in wanted if s % args.shard_n == args.shard_k - 1
           and scene_split(s, args.split_parts, args.seed) in args.split_list]
    base = (SEQUENCE_VIEW_BASE if args.sequence else FAMILY_VIEW_BASE)[args.family]
    todo = [s for s in ids if not all(rend.finished(base + s * per_scene + i) for i in range(per_scene))]
    todo_views = len(todo) * per_scene
    if args.max_views:
        todo_views = min(todo_views, args.max_views)
    shape = (f"{args.paths} paths x {args.sequence} frames" if args.sequence else
             f"{args.points} points x {args.heights} heights x {args.angles} angles")
    print(f"render_cycles: {args.family} family, {len(wanted)} scenes x {per_scene} views "
          f"({shape}), {len(ids)} scenes in "
          f"shard {args.shard}, {len(ids) - len(todo)} done, {len(todo)} to render -> {args.out}", flush=True)
    skipped = []
    for sid in todo:
        if args.max_views and rend.done >= args.max_views:
            break
        t0 = time.time()
        try:
            random_scenes.clear_scene(scene)
            rend.cam = camera(scene, args)
            built = builder(args.seed, sid)
            points, info = built.build(scene, args.points, args.heights, args.height_min, args.height_max)
        except Exception as e:  # a scene that cannot be built is skipped, the run goes on
            print(f"render_cycles: scene {sid}: build failed ({type(e).__name__}: {e}); skipped", flush=True)
            skipped.append(sid)
            continue
        t_build = time.time() - t0
        if len(points) < args.points:
            print(f"render_cycles: scene {sid} ({info['layout']}): only {len(points)} of {args.points} key "
                  f"points are free of geometry at every height; skipped", flush=True)
            skipped.append(sid)
            continue
        if args.sequence:
            views = sequence_views(args, sid, points, built, bpy.context.evaluated_depsgraph_get())
            info["motions"] = [v["motion"] for v in views if v["frame"] == 0]
        else:
            views = random_views(args, sid, points)
        split = views[0]["split"]
        # brightness: a 75th-percentile luminance of 0.25 * 2^U(-1.5, 1.5), so scenes differ in
        # exposure but none is black or blown out
        target = 0.25 * 2 ** random.Random(f"exposure:{args.seed}:{sid}").uniform(-1.5, 1.5)
        t1 = time.time()
        exposure, med = auto_exposure(rend, [v for v in views if v["height_index"] == 0 and v["angle_index"] == 0],
                                      target)
        info.update(exposure=round(exposure, 5), probe_p75=round(med, 6), target_p75=round(target, 4),
                    probe_seconds=round(time.time() - t1, 3))
        print(f"render_cycles: scene {sid} ({info['layout']}, {info['lighting']}, {split}): built in "
              f"{t_build:.2f}s, {info['objects']} objects, {info['materials']} materials, exposure "
              f"{exposure:.3g} (probe {info['probe_seconds']:.2f}s)", flush=True)
        meta = dict(scene=sid, seed=args.seed, split=split, build_seconds=round(t_build, 3), **info)
        meta_p = os.path.join(rend.meta_dir, scene_record_name(args.family, sid))
        with open(meta_p + ".tmp", "w") as f:
            json.dump(meta, f)
        os.replace(meta_p + ".tmp", meta_p)
        for v in views:
            if args.max_views and rend.done >= args.max_views:
                break
            if not rend.finished(v["view"]):
                rend.render(v, todo_views)
        if args.save_blend and sid == todo[0]:
            bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(args.save_blend))
    n = write_manifest(args.out, rend.meta_dir)
    if skipped:
        print(f"render_cycles: skipped scenes {skipped} (see above)", flush=True)
    print(f"render_cycles: manifest.csv has {n} views", flush=True)


def main(argv):
    args = parse_args(argv)
    if bpy is None:
        die("this script needs Blender's Python module: pip install bpy==5.0.1 (Python 3.11)")
    args.builtin = args.scene is None
    os.makedirs(args.out, exist_ok=True)
    if args.family in SCENE_FAMILIES:
        return main_random(args)

    if args.builtin:
        builder = SceneBuilder(args.seed)
        scene = builder.build()
    else:
        bpy.ops.wm.open_mainfile(filepath=os.path.abspath(args.scene))
        scene = bpy.context.scene
        builder = None
    if args.points_file:
        points = read_points_file(args.points_file)
    elif builder is not None:
        all_pts = builder.key_points()
        if args.points > len(all_pts):
            die(f"the built-in scene has {len(all_pts)} key points; --points {args.points} is too many")
        order = list(range(len(all_pts)))
        random.Random(args.seed).shuffle(order)
        points = [all_pts[i] for i in sorted(order[: args.points])]
    else:
        points = sample_points(scene, args.points, random.Random(args.seed))
    if args.save_blend:
        bpy.ops.wm.save_as_mainfile(filepath=os.path.abspath(args.save_blend))

    rend = Renderer(args, scene)
    views = sweep(args, points)
    family = "plaza" if args.builtin else "blend"
    for v in views:
        v.update(scene=0, family=family)
    if args.view_id_list is not None:
        in_sweep = {v["view"] for v in views}
        missing = [i for i in args.view_id_list if i not in in_sweep]
        if missing:
            die(f"--view-ids: {len(missing)} ids are not in this sweep of {len(views)} views "
                f"(first: {missing[:5]}); the sweep flags must match the run that named them")
        wanted = set(args.view_id_list)
        print(f"render_cycles: --view-ids names {len(wanted)} of the sweep's {len(views)} views", flush=True)
        views = [v for v in views if v["view"] in wanted]
    mine = [v for v in views if v["view"] % args.shard_n == args.shard_k - 1]
    if args.order == "random":  # one fixed permutation per seed, so reruns continue the same order
        random.Random(args.seed * 31 + 5).shuffle(mine)
    todo = [v for v in mine if not rend.finished(v["view"])]
    n_done = len(mine) - len(todo)
    if args.max_views:
        todo = todo[: args.max_views]
    print(f"render_cycles: {len(views)} views in the sweep, {len(mine)} in shard {args.shard}, "
          f"{n_done} done, {len(todo)} to render -> {args.out}", flush=True)
    if todo:
        rend.warm_up(todo[0])
    for v in todo:
        rend.render(v, len(todo))
    n = write_manifest(args.out, rend.meta_dir)
    print(f"render_cycles: manifest.csv has {n} views", flush=True)


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])

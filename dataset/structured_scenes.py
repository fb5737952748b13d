"""The structured scene family of ``render_cycles.py --family structured``.

Scenes like the ones simulators, games and synthetic-data pipelines render: arranged spaces
with furniture and objects assembled from parts and placed the way people place them, lit by
the sun and the sky through openings, by lamps, or mostly by bounce light. Built from scratch
with the ``bpy.data`` API only (no ``bpy.ops``), deterministically from ``(seed, scene_id)``.

* kinds (``KINDS``): interiors — living room, kitchen, office, bedroom, classroom, warehouse,
  shop, hallway; exteriors — street between buildings, park, parking lot, industrial yard,
  forest clearing;
* furniture and objects from parts: tables, chairs, sofas, beds, desks with screens, shelves
  of books, kitchen counters, cabinets, rugs, potted plants, lamps, picture frames,
  radiators, pallet racks with crates, buildings with window grids, cars, street lamps,
  trees, bushes, benches, fences, bollards, bins, shipping containers, rocks and logs;
* materials (Principled BSDF, procedural): wood grain and planks, ceramic tiles with grout,
  brick, plaster and paint, concrete, asphalt, marble, fabric (sheen), leather, brushed and
  polished metal, painted metal (coat), plastic, glass, foliage, grass, bark, emissive
  screens, shades and signs — texture on colour, roughness and bump; every material writes
  its true roughness to the ``Roughness`` AOV, as the random family's do;
* light: interiors by day (sun + sky through the windows), mostly bounce (a dark room with one
  sunlit window), evening (ceiling and table lamps, a faint sky) and night (lamps only);
  exteriors by sun, overcast, dusk (low warm sun, street lamps on) and night (street lamps).

``StructuredScene(seed, scene_id).build(scene, n_points, heights, ...)`` fills ``scene`` (after
``random_scenes.clear_scene``) and returns the key points and a dict describing the draw, as
``RandomScene`` does: the renderer and the camera checks are shared.
"""

from __future__ import annotations

import math
import random

import bpy  # type: ignore
from mathutils import Vector  # type: ignore

from random_scenes import RandomScene, blackbody, set_roughness, socket

INTERIORS = ["living", "kitchen", "office", "bedroom", "classroom", "warehouse", "shop", "hallway"]
EXTERIORS = ["street", "park", "parking", "yard", "forest"]
KINDS = INTERIORS + EXTERIORS
# draw weights: interiors slightly more often (they are where 1-spp noise is worst)
KIND_WEIGHTS = [10, 8, 9, 8, 6, 7, 6, 6, 10, 8, 5, 6, 5]
INTERIOR_LIGHTS = ["day", "bounce", "evening", "night"]
EXTERIOR_LIGHTS = ["sun", "overcast", "dusk", "night"]


def facing_x(side):
    """The turn that makes a part's local +v axis point from x = side * D to the origin."""
    return math.pi / 2 if side > 0 else -math.pi / 2


def lin(rgb):
    """sRGB-ish 0..1 colour to linear."""
    return tuple(c ** 2.2 for c in rgb)


def jitter(rng, rgb, amount=0.08):
    return tuple(min(1.0, max(0.0, c + rng.uniform(-amount, amount))) for c in rgb)


# base colours (sRGB) of the material classes; each use jitters them
WOODS = [(0.55, 0.36, 0.2), (0.72, 0.53, 0.33), (0.36, 0.22, 0.12), (0.82, 0.68, 0.48), (0.45, 0.28, 0.18)]
PAINTS = [(0.92, 0.9, 0.85), (0.85, 0.82, 0.75), (0.7, 0.78, 0.82), (0.82, 0.72, 0.6), (0.6, 0.7, 0.6),
          (0.95, 0.95, 0.95), (0.5, 0.55, 0.65), (0.85, 0.6, 0.5), (0.35, 0.4, 0.45)]
FABRICS = [(0.6, 0.15, 0.12), (0.2, 0.3, 0.55), (0.35, 0.5, 0.3), (0.7, 0.65, 0.55), (0.25, 0.25, 0.28),
           (0.8, 0.55, 0.2), (0.5, 0.35, 0.55), (0.15, 0.45, 0.5)]
PLASTICS = [(0.9, 0.9, 0.9), (0.1, 0.1, 0.1), (0.8, 0.2, 0.15), (0.15, 0.35, 0.75), (0.95, 0.75, 0.1),
            (0.2, 0.6, 0.3), (0.95, 0.5, 0.1)]
CARS = [(0.7, 0.05, 0.05), (0.05, 0.1, 0.35), (0.8, 0.8, 0.82), (0.05, 0.05, 0.05), (0.35, 0.36, 0.38),
        (0.9, 0.9, 0.88), (0.1, 0.3, 0.15), (0.85, 0.6, 0.1)]
BRICKS = [(0.55, 0.22, 0.14), (0.65, 0.35, 0.22), (0.45, 0.2, 0.15), (0.75, 0.62, 0.45), (0.5, 0.45, 0.42)]


class StructuredScene(RandomScene):
    """One structured scene; the building blocks (meshes, walls, openings, camera checks) are
    the random family's."""

    def __init__(self, seed: int, scene_id: int):
        super().__init__(seed, scene_id)
        # str seeds are hashed with SHA-512: the same on every machine and Python run
        self.rng = random.Random(f"lightspeed-structured:{seed}:{scene_id}")
        self.lib = {}
        self.kind = None
        self.lamps = []  # (x, y, z, kind) of lamps the lighting may switch on

    # -- materials -----------------------------------------------------------------------------
    def mat(self, cls, axis="xy", color=None):
        """A material of class ``cls``; ``axis`` orients 2-D patterns (bricks, tiles, planks) to
        the surface they go on: 'xy' floors, 'xz' / 'yz' walls along x / y. Cached per
        (class, colour draw, axis), so a room's walls share one."""
        # two draws per class and scene when no colour is given: a room's fabrics differ
        key = (cls, axis, color, self.rng.randrange(2) if color is None else 0)
        if key not in self.lib:
            self.lib[key] = self.new_material(cls, axis, color)
        return self.lib[key]

    def window_glass(self):
        """Architectural glass for window panes: glass to camera and glossy rays, transparent
        to shadow and diffuse rays. Without it (caustics are off, as in the dataset's light
        paths) every pane is opaque to the sun and the sky, and a room by day is black."""
        m = bpy.data.materials.new(f"window{len(self.mats)}")
        m.use_nodes = True
        nodes, links = m.node_tree.nodes, m.node_tree.links
        bsdf = nodes.get("Principled BSDF")
        bsdf.inputs["Transmission Weight"].default_value = 1.0
        bsdf.inputs["IOR"].default_value = 1.5
        tr = nodes.new("ShaderNodeBsdfTransparent")
        lp = nodes.new("ShaderNodeLightPath")
        mx = nodes.new("ShaderNodeMath")
        mx.operation = "MAXIMUM"
        links.new(lp.outputs["Is Shadow Ray"], mx.inputs[0])
        links.new(lp.outputs["Is Diffuse Ray"], mx.inputs[1])
        mix = nodes.new("ShaderNodeMixShader")
        links.new(mx.outputs["Value"], mix.inputs["Fac"])
        links.new(bsdf.outputs["BSDF"], mix.inputs[1])
        links.new(tr.outputs["BSDF"], mix.inputs[2])
        links.new(mix.outputs["Shader"], nodes.get("Material Output").inputs["Surface"])
        set_roughness(nodes, links, bsdf, 0.0)
        self.mats.append(m)
        return m

    def new_material(self, cls, axis, color):
        r = self.rng
        if cls == "window":
            return self.window_glass()
        m = bpy.data.materials.new(f"{cls}{len(self.mats)}")
        m.use_nodes = True
        nodes, links = m.node_tree.nodes, m.node_tree.links
        bsdf = nodes.get("Principled BSDF")
        geo = nodes.new("ShaderNodeNewGeometry")
        vec = geo.outputs["Position"]
        if axis != "xy":  # turn the wall's plane onto the texture's xy
            mp = nodes.new("ShaderNodeMapping")
            mp.inputs["Rotation"].default_value = ((math.pi / 2, 0, 0) if axis == "xz" else (math.pi / 2, 0, math.pi / 2))
            links.new(vec, mp.inputs["Vector"])
            vec = mp.outputs["Vector"]

        def mix(fac, c1, c2):
            mx = nodes.new("ShaderNodeMix")
            mx.data_type = "RGBA"
            socket(mx.inputs, "A_Color").default_value = (*lin(c1), 1)
            socket(mx.inputs, "B_Color").default_value = (*lin(c2), 1)
            links.new(fac, socket(mx.inputs, "Factor_Float"))
            return socket(mx.outputs, "Result_Color")

        def tex(kind, scale, **inputs):
            t = nodes.new(kind)
            links.new(vec, t.inputs["Vector"])
            if "Scale" in t.inputs:
                t.inputs["Scale"].default_value = scale
            for k, v in inputs.items():
                t.inputs[k].default_value = v
            return t

        def fac_of(t):
            return t.outputs["Fac"] if "Fac" in t.outputs else t.outputs["Factor"]

        def bump(height, strength):
            b = nodes.new("ShaderNodeBump")
            b.inputs["Strength"].default_value = strength
            links.new(height, b.inputs["Height"])
            links.new(b.outputs["Normal"], bsdf.inputs["Normal"])

        def rough_from(fac, lo, hi):
            mr = nodes.new("ShaderNodeMapRange")
            mr.inputs["To Min"].default_value = lo
            mr.inputs["To Max"].default_value = hi
            links.new(fac, mr.inputs["Value"])
            return mr.outputs["Result"]

        def grain(c1, scale):
            """wood grain: distorted wave bands along x, two shades of the wood"""
            w = tex("ShaderNodeTexWave", scale, Distortion=r.uniform(4, 12), Detail=3.0)
            w.bands_direction = "X"
            c2 = tuple(c * r.uniform(0.55, 0.75) for c in c1)
            return mix(fac_of(w), c1, c2), fac_of(w)

        rough = 0.5
        rough_out = None
        base = None
        c = color
        if cls in ("wood", "planks"):
            c1 = jitter(r, c or r.choice(WOODS), 0.06)
            if cls == "planks":  # boards of one wood with thin dark joints
                b = tex("ShaderNodeTexBrick", 1.0, **{"Mortar Size": 0.004, "Bias": r.uniform(-0.3, 0.3),
                                                   "Brick Width": r.uniform(0.8, 1.6), "Row Height": r.uniform(0.1, 0.22)})
                b.offset = r.uniform(0.3, 0.6)
                b.inputs["Color1"].default_value = (*lin(c1), 1)
                b.inputs["Color2"].default_value = (*lin(tuple(x * 0.8 for x in c1)), 1)
                b.inputs["Mortar"].default_value = (*lin(tuple(x * 0.3 for x in c1)), 1)
                g, gf = grain(c1, r.uniform(1.5, 4))
                mm = nodes.new("ShaderNodeMix")
                mm.data_type = "RGBA"
                mm.blend_type = "MULTIPLY"
                socket(mm.inputs, "Factor_Float").default_value = 0.6
                links.new(b.outputs["Color"], socket(mm.inputs, "A_Color"))
                links.new(g, socket(mm.inputs, "B_Color"))
                base = socket(mm.outputs, "Result_Color")
                bump(b.outputs["Fac"], 0.3)
                rough_out = rough_from(gf, 0.25, r.uniform(0.4, 0.7))
            else:
                base, gf = grain(c1, r.uniform(2, 8))
                rough_out = rough_from(gf, r.uniform(0.2, 0.4), r.uniform(0.45, 0.75))
                bump(gf, 0.05)
        elif cls == "tiles":
            c1 = jitter(r, c or r.choice([(0.9, 0.9, 0.88), (0.3, 0.3, 0.32), (0.75, 0.8, 0.85),
                                          (0.8, 0.7, 0.55), (0.55, 0.6, 0.5), (0.85, 0.85, 0.8)]), 0.04)
            size = r.choice([0.15, 0.2, 0.3, 0.45, 0.6])
            if r.random() < 0.35:  # checkerboard of two tiles
                t = tex("ShaderNodeTexChecker", 1.0 / size)
                c2 = jitter(r, r.choice([(0.1, 0.1, 0.1), (0.6, 0.2, 0.15), (0.2, 0.3, 0.5)]), 0.05)
                base = mix(fac_of(t), c1, c2)
            else:
                b = tex("ShaderNodeTexBrick", 1.0, **{"Mortar Size": 0.006, "Brick Width": size,
                                                   "Row Height": size, "Mortar Smooth": 0.1})
                b.offset = r.choice([0.0, 0.5])
                b.inputs["Color1"].default_value = (*lin(c1), 1)
                b.inputs["Color2"].default_value = (*lin(jitter(r, c1, 0.05)), 1)
                b.inputs["Mortar"].default_value = (*lin(jitter(r, (0.45, 0.43, 0.4), 0.1)), 1)
                base = b.outputs["Color"]
                bump(b.outputs["Fac"], 0.25)
                rough_out = rough_from(b.outputs["Fac"], r.uniform(0.05, 0.25), 0.8)
        elif cls == "brick":
            c1 = jitter(r, c or r.choice(BRICKS), 0.05)
            b = tex("ShaderNodeTexBrick", 1.0, **{"Mortar Size": 0.012, "Brick Width": 0.25, "Row Height": 0.075})
            b.inputs["Color1"].default_value = (*lin(c1), 1)
            b.inputs["Color2"].default_value = (*lin(tuple(x * 0.75 for x in c1)), 1)
            b.inputs["Mortar"].default_value = (*lin((0.6, 0.58, 0.55)), 1)
            b.inputs["Bias"].default_value = r.uniform(-0.5, 0.5)
            base = b.outputs["Color"]
            bump(b.outputs["Fac"], 0.5)
            rough = r.uniform(0.7, 0.95)
        elif cls in ("plaster", "paint"):
            c1 = jitter(r, c or r.choice(PAINTS), 0.04)
            n = tex("ShaderNodeTexNoise", r.uniform(2, 20), Detail=4.0)
            base = mix(fac_of(n), c1, tuple(x * r.uniform(0.88, 0.97) for x in c1))
            rough = r.uniform(0.55, 0.9) if cls == "plaster" else r.uniform(0.3, 0.6)
            if cls == "plaster":
                bump(fac_of(n), 0.05)
        elif cls in ("concrete", "asphalt"):
            c1 = jitter(r, c or ((0.55, 0.54, 0.52) if cls == "concrete" else (0.12, 0.12, 0.13)), 0.05)
            n = tex("ShaderNodeTexNoise", r.uniform(5, 40), Detail=8.0, Roughness=0.7)
            v = tex("ShaderNodeTexVoronoi", r.uniform(20, 80))
            base = mix(fac_of(n), c1, tuple(x * 0.7 for x in c1))
            bump(v.outputs["Distance"], 0.15)
            rough_out = rough_from(fac_of(n), 0.6, 0.95)
        elif cls == "marble":
            c1 = jitter(r, c or r.choice([(0.92, 0.91, 0.88), (0.2, 0.2, 0.22), (0.85, 0.8, 0.72)]), 0.03)
            w = tex("ShaderNodeTexWave", r.uniform(1, 4), Distortion=r.uniform(8, 20), Detail=6.0)
            base = mix(fac_of(w), c1, tuple(x * 0.55 for x in c1))
            rough = r.uniform(0.03, 0.2)
            bsdf.inputs["Coat Weight"].default_value = r.uniform(0.3, 1.0)
        elif cls == "fabric":
            c1 = jitter(r, c or r.choice(FABRICS), 0.06)
            t = (tex("ShaderNodeTexChecker", r.uniform(30, 120)) if r.random() < 0.3 else
                 tex("ShaderNodeTexWave", r.uniform(40, 150), Distortion=0.5))
            base = mix(fac_of(t), c1, tuple(x * r.uniform(0.6, 0.9) for x in c1))
            rough = r.uniform(0.7, 1.0)
            bsdf.inputs["Sheen Weight"].default_value = r.uniform(0.3, 1.0)
            bump(fac_of(t), 0.1)
        elif cls == "leather":
            c1 = jitter(r, c or r.choice([(0.3, 0.17, 0.1), (0.1, 0.08, 0.07), (0.55, 0.35, 0.2)]), 0.04)
            n = tex("ShaderNodeTexVoronoi", r.uniform(60, 200))
            base = mix(n.outputs["Distance"], c1, tuple(x * 0.8 for x in c1))
            rough = r.uniform(0.3, 0.55)
            bump(n.outputs["Distance"], 0.1)
        elif cls in ("metal", "chrome"):
            c1 = c or r.choice([(0.9, 0.9, 0.9), (0.95, 0.8, 0.55), (0.95, 0.65, 0.5), (0.7, 0.7, 0.72)])
            bsdf.inputs["Metallic"].default_value = 1.0
            if cls == "chrome":
                base_c = c1
                rough = r.uniform(0.02, 0.12)
            else:  # brushed: streaks along x
                n = tex("ShaderNodeTexNoise", 1.0, Detail=6.0)
                mp = nodes.new("ShaderNodeMapping")
                mp.inputs["Scale"].default_value = (2.0, 200.0, 2.0)
                links.new(vec, mp.inputs["Vector"])
                links.new(mp.outputs["Vector"], n.inputs["Vector"])
                rough_out = rough_from(fac_of(n), r.uniform(0.15, 0.3), r.uniform(0.35, 0.55))
                base_c = c1
            base = None
            bsdf.inputs["Base Color"].default_value = (*lin(base_c), 1)
        elif cls == "painted":  # painted metal: a car body, a container, a bin
            c1 = c or r.choice(CARS)
            bsdf.inputs["Base Color"].default_value = (*lin(c1), 1)
            bsdf.inputs["Metallic"].default_value = r.uniform(0.0, 0.6)
            bsdf.inputs["Coat Weight"].default_value = r.uniform(0.4, 1.0)
            bsdf.inputs["Coat Roughness"].default_value = r.uniform(0.0, 0.1)
            rough = r.uniform(0.2, 0.5)
        elif cls == "corrugated":  # container walls: ribs as bump, chipped paint
            c1 = c or r.choice(CARS + PLASTICS)
            w = tex("ShaderNodeTexWave", 8.0)
            w.wave_profile = "SIN"
            bump(fac_of(w), 0.6)
            n = tex("ShaderNodeTexNoise", r.uniform(3, 10), Detail=6.0)
            base = mix(fac_of(n), c1, tuple(x * 0.6 for x in c1))
            bsdf.inputs["Metallic"].default_value = 0.3
            rough_out = rough_from(fac_of(n), 0.35, 0.8)
        elif cls == "plastic":
            bsdf.inputs["Base Color"].default_value = (*lin(c or r.choice(PLASTICS)), 1)
            rough = r.uniform(0.1, 0.5)
        elif cls == "rubber":
            bsdf.inputs["Base Color"].default_value = (*lin((0.04, 0.04, 0.045)), 1)
            rough = r.uniform(0.6, 0.9)
        elif cls == "glass":
            bsdf.inputs["Transmission Weight"].default_value = 1.0
            bsdf.inputs["IOR"].default_value = 1.5
            bsdf.inputs["Base Color"].default_value = (*lin(c or (0.95, 0.97, 0.97)), 1)
            rough = r.uniform(0.0, 0.05)
        elif cls in ("foliage", "grass"):
            c1 = jitter(r, c or r.choice([(0.2, 0.42, 0.12), (0.3, 0.5, 0.15), (0.15, 0.3, 0.1),
                                          (0.45, 0.5, 0.2), (0.55, 0.4, 0.12)]), 0.05)
            v = tex("ShaderNodeTexVoronoi", r.uniform(8, 30) if cls == "foliage" else r.uniform(30, 90))
            n = tex("ShaderNodeTexNoise", r.uniform(1, 4), Detail=3.0)
            m1 = mix(v.outputs["Distance"], c1, tuple(x * 0.55 for x in c1))
            mm = nodes.new("ShaderNodeMix")
            mm.data_type = "RGBA"
            links.new(fac_of(n), socket(mm.inputs, "Factor_Float"))
            links.new(m1, socket(mm.inputs, "A_Color"))
            socket(mm.inputs, "B_Color").default_value = (*lin(jitter(r, c1, 0.12)), 1)
            base = socket(mm.outputs, "Result_Color")
            bump(v.outputs["Distance"], 0.4)
            rough = r.uniform(0.5, 0.9)
            bsdf.inputs["Sheen Weight"].default_value = r.uniform(0.0, 0.5)
        elif cls == "bark":
            c1 = jitter(r, c or (0.3, 0.22, 0.16), 0.05)
            w = tex("ShaderNodeTexWave", r.uniform(3, 8), Distortion=6.0, Detail=4.0)
            w.bands_direction = "Z"
            base = mix(fac_of(w), c1, tuple(x * 0.5 for x in c1))
            bump(fac_of(w), 0.8)
            rough = 0.9
        elif cls in ("emission", "screen", "shade"):
            warm = blackbody(r.uniform(2400, 6500))
            if cls == "screen":  # a lit display: a blurry picture
                n = tex("ShaderNodeTexNoise", r.uniform(1, 5), Detail=2.0)
                col = mix(fac_of(n), r.choice(PLASTICS), r.choice(FABRICS))
                links.new(col, bsdf.inputs["Emission Color"])
                bsdf.inputs["Emission Strength"].default_value = r.uniform(1, 6)
                bsdf.inputs["Base Color"].default_value = (0.02, 0.02, 0.02, 1)
                rough = 0.1
            elif cls == "shade":  # a translucent lamp shade: glows a little
                bsdf.inputs["Base Color"].default_value = (*lin(jitter(r, (0.9, 0.85, 0.75), 0.08)), 1)
                bsdf.inputs["Emission Color"].default_value = (*warm, 1)
                bsdf.inputs["Emission Strength"].default_value = r.uniform(0.5, 3)
                rough = 0.8
            else:
                bsdf.inputs["Emission Color"].default_value = (*(c or warm), 1)
                bsdf.inputs["Emission Strength"].default_value = r.uniform(3, 25)
                bsdf.inputs["Base Color"].default_value = (0.8, 0.8, 0.8, 1)
        else:
            raise ValueError(f"unknown material class {cls!r}")
        if base is not None:
            links.new(base, bsdf.inputs["Base Color"])
        set_roughness(nodes, links, bsdf, rough, rough_out)
        self.mats.append(m)
        return m

    def pick(self):
        """Random-family props are not used here; a neutral fallback."""
        return self.mat("plastic")

    # -- parts ---------------------------------------------------------------------------------
    def cyl(self, m, x, y, z, rad, h, rot=(0, 0, 0)):
        return self.add("cyl", m, (x, y, z), (2 * rad, 2 * rad, h), rot)

    def at(self, x, y, rz, u, v):
        """(x, y) + (u, v) turned by rz: a part's position in an object's own frame."""
        c, s = math.cos(rz), math.sin(rz)
        return x + c * u - s * v, y + s * u + c * v

    def part(self, m, x, y, rz, u, v, z, size):
        px, py = self.at(x, y, rz, u, v)
        return self.box(m, (px, py, z), size, rz)

    def table(self, x, y, rz, w=None, d=None, h=None, top=None, legs=None):
        r = self.rng
        w = w or r.uniform(0.8, 2.0)
        d = d or r.uniform(0.6, 1.0)
        h = h or r.uniform(0.72, 0.78)
        top = top or self.mat(r.choice(["wood", "wood", "marble", "plastic"]))
        legs = legs or self.mat(r.choice(["wood", "metal", "painted"]))
        self.part(top, x, y, rz, 0, 0, h - 0.02, (w, d, 0.04))
        for su in (-1, 1):
            for sv in (-1, 1):
                px, py = self.at(x, y, rz, su * (w / 2 - 0.06), sv * (d / 2 - 0.06))
                self.box(legs, (px, py, (h - 0.04) / 2), (0.05, 0.05, h - 0.04), rz)
        return h

    def chair(self, x, y, rz, m=None, seat=None):
        r = self.rng
        m = m or self.mat(r.choice(["wood", "metal", "plastic"]))
        seat = seat or (m if r.random() < 0.5 else self.mat(r.choice(["fabric", "leather"])))
        sh = r.uniform(0.43, 0.48)
        s = r.uniform(0.4, 0.5)
        self.part(seat, x, y, rz, 0, 0, sh, (s, s, 0.05))
        self.part(seat, x, y, rz, 0, -s / 2 + 0.02, sh + 0.22, (s, 0.04, 0.4))
        for su in (-1, 1):
            for sv in (-1, 1):
                px, py = self.at(x, y, rz, su * (s / 2 - 0.03), sv * (s / 2 - 0.03))
                self.box(m, (px, py, sh / 2), (0.035, 0.035, sh), rz)

    def sofa(self, x, y, rz):
        r = self.rng
        f = self.mat(r.choice(["fabric", "fabric", "leather"]))
        w, d = r.uniform(1.6, 2.6), r.uniform(0.8, 1.0)
        self.part(f, x, y, rz, 0, 0, 0.22, (w, d, 0.3))
        self.part(f, x, y, rz, 0, -d / 2 + 0.1, 0.55, (w, 0.2, 0.5))
        for su in (-1, 1):
            self.part(f, x, y, rz, su * (w / 2 - 0.1), 0, 0.4, (0.2, d, 0.35))
        n = r.randint(2, 3)
        cw = (w - 0.4) / n
        for i in range(n):  # seat cushions, a gap between each
            self.part(f, x, y, rz, -w / 2 + 0.2 + cw * (i + 0.5), 0.05, 0.42, (cw - 0.02, d - 0.25, 0.12))
        if r.random() < 0.6:  # throw pillows in another fabric
            p = self.mat("fabric")
            for su in (-1, 1):
                self.part(p, x, y, rz, su * (w / 2 - 0.45), -d / 2 + 0.3, 0.62, (0.4, 0.12, 0.35))

    def bed(self, x, y, rz):
        r = self.rng
        frame = self.mat("wood")
        w, d = r.choice([(0.9, 2.0), (1.4, 2.0), (1.6, 2.1), (1.8, 2.1)])
        self.part(frame, x, y, rz, 0, 0, 0.15, (w + 0.06, d + 0.06, 0.3))
        self.part(frame, x, y, rz, 0, -d / 2 - 0.03, 0.55, (w + 0.06, 0.06, 1.1))
        self.part(self.mat("fabric", color=(0.92, 0.92, 0.9)), x, y, rz, 0, 0, 0.4, (w, d, 0.2))
        self.part(self.mat("fabric"), x, y, rz, 0, 0.25, 0.52, (w + 0.02, d * 0.6, 0.05))
        for su in ((-1, 1) if w > 1.2 else (0,)):
            self.part(self.mat("fabric", color=(0.95, 0.95, 0.95)), x, y, rz, su * w / 4, -d / 2 + 0.25,
                      0.56, (min(0.6, w / 2 - 0.05), 0.35, 0.12))

    def shelf(self, x, y, rz, w=None, h=None, d=0.32, books=True):
        """A bookcase: sides, boards, and rows of books of many colours (thin repeated detail)."""
        r = self.rng
        m = self.mat(r.choice(["wood", "wood", "painted"]))
        w = w or r.uniform(0.8, 1.6)
        h = h or r.uniform(1.2, 2.2)
        for su in (-1, 1):
            self.part(m, x, y, rz, su * w / 2, 0, h / 2, (0.03, d, h))
        self.part(m, x, y, rz, 0, -d / 2 + 0.01, h / 2, (w, 0.01, h))
        n = max(2, int(h / 0.36))
        for i in range(n + 1):
            z = 0.03 + i * (h - 0.05) / n
            self.part(m, x, y, rz, 0, 0, z, (w, d, 0.025))
            if books and i < n and r.random() < 0.85:
                u = -w / 2 + 0.03
                while u < w / 2 - 0.06:
                    bw = r.uniform(0.02, 0.06)
                    bh = r.uniform(0.18, min(0.32, (h - 0.05) / n - 0.03))
                    if r.random() < 0.12:
                        u += r.uniform(0.05, 0.2)
                        continue
                    cover = self.mat("paint", color=r.choice(FABRICS + PLASTICS + PAINTS))
                    self.part(cover, x, y, rz, u + bw / 2, 0.02, z + 0.0125 + bh / 2, (bw, d * 0.8, bh))
                    u += bw + 0.003

    def counter(self, x, y, rz, w):
        """Kitchen cabinets with doors, handles and a stone top."""
        r = self.rng
        body = self.mat(r.choice(["paint", "wood", "plastic"]))
        top = self.mat(r.choice(["marble", "marble", "wood", "concrete"]))
        handle = self.mat(r.choice(["metal", "chrome"]))
        self.part(body, x, y, rz, 0, 0, 0.45, (w, 0.6, 0.86))
        self.part(top, x, y, rz, 0, 0.01, 0.9, (w + 0.02, 0.64, 0.04))
        n = max(1, int(w / 0.6))
        dw = w / n
        for i in range(n):
            u = -w / 2 + dw * (i + 0.5)
            self.part(body, x, y, rz, u, 0.305, 0.45, (dw - 0.01, 0.02, 0.8))
            self.part(handle, x, y, rz, u + dw * 0.35, 0.325, 0.65, (0.02, 0.02, 0.15))
        if r.random() < 0.7:  # wall cabinets above
            self.part(body, x, y, rz, 0, -0.12, 1.85, (w, 0.35, 0.7))

    def cabinet(self, x, y, rz):
        r = self.rng
        m = self.mat(r.choice(["wood", "paint", "painted"]))
        w, h = r.uniform(0.5, 1.2), r.uniform(0.6, 1.9)
        self.part(m, x, y, rz, 0, 0, h / 2, (w, 0.45, h))
        k = self.mat("chrome")
        for i in range(r.randint(1, 4)):
            z = h * (i + 0.5) / 4 + 0.1
            if z < h - 0.05:
                self.part(k, x, y, rz, 0, 0.235, z, (0.12, 0.02, 0.02))

    def desk(self, x, y, rz):
        h = self.table(x, y, rz, w=self.rng.uniform(1.2, 1.8), d=0.75)
        frame = self.mat("plastic", color=(0.08, 0.08, 0.08))
        sw = self.rng.uniform(0.5, 0.7)
        self.part(frame, x, y, rz, 0, -0.15, h + 0.35, (sw + 0.03, 0.03, sw * 0.6 + 0.03))
        self.part(self.mat("screen"), x, y, rz, 0, -0.13, h + 0.35, (sw, 0.005, sw * 0.6))
        self.part(frame, x, y, rz, 0, -0.2, h + 0.1, (0.05, 0.05, 0.2))
        self.part(frame, x, y, rz, 0, 0.12, h + 0.01, (0.45, 0.15, 0.02))  # keyboard
        self.chair(*self.at(x, y, rz, 0, 0.6), rz)

    def rug(self, x, y, rz, w, d):
        self.part(self.mat("fabric"), x, y, rz, 0, 0, 0.005, (w, d, 0.01))

    def plant(self, x, y, s=1.0):
        r = self.rng
        pot = self.mat(r.choice(["plastic", "concrete", "paint"]))
        ph = 0.3 * s
        self.cyl(pot, x, y, ph / 2, 0.15 * s, ph)
        leaf = self.mat("foliage")
        for _ in range(r.randint(3, 7)):
            rr = r.uniform(0.12, 0.25) * s
            self.add("sphere", leaf, (x + r.uniform(-0.15, 0.15) * s, y + r.uniform(-0.15, 0.15) * s,
                                      ph + rr + r.uniform(0, 0.5) * s), (2 * rr, 2 * rr, 2 * rr * r.uniform(0.7, 1.3)))

    def floor_lamp(self, x, y):
        r = self.rng
        m = self.mat(r.choice(["metal", "chrome", "painted"]))
        h = r.uniform(1.4, 1.8)
        self.cyl(m, x, y, 0.015, 0.15, 0.03)
        self.cyl(m, x, y, h / 2, 0.012, h)
        self.cyl(self.mat("shade"), x, y, h + 0.1, 0.2, 0.25)
        self.lamps.append((x, y, h - 0.1, "POINT"))  # under the (opaque, closed) shade

    def table_lamp(self, x, y, z):
        m = self.mat(self.rng.choice(["metal", "plastic"]))
        self.cyl(m, x, y, z + 0.15, 0.02, 0.3)
        self.cyl(self.mat("shade"), x, y, z + 0.36, 0.12, 0.18)
        self.lamps.append((x, y, z + 0.22, "POINT"))

    def frame_on_wall(self, x, y, rz, z):
        r = self.rng
        w, h = r.uniform(0.3, 1.2), r.uniform(0.3, 0.9)
        self.part(self.mat(r.choice(["wood", "metal", "painted"])), x, y, rz, 0, 0, z, (w + 0.06, 0.03, h + 0.06))
        pic = self.mat(r.choice(["fabric", "marble", "paint", "tiles"]), axis="xz")
        self.part(pic, x, y, rz, 0, 0.016, z, (w, 0.005, h))

    def radiator(self, x, y, rz, w):
        m = self.mat("paint", color=(0.93, 0.93, 0.92))
        n = int(w / 0.05)
        for i in range(n):  # fins: thin repeated structure
            self.part(m, x, y, rz, -w / 2 + (i + 0.5) * w / n, 0, 0.45, (0.02, 0.08, 0.6))

    def rack(self, x, y, rz, w, h):
        """A pallet rack: orange beams, blue uprights, pallets with crates and boxes."""
        r = self.rng
        up = self.mat("painted", color=(0.1, 0.2, 0.6))
        beam = self.mat("painted", color=(0.95, 0.45, 0.05))
        pallet = self.mat("wood", color=(0.75, 0.6, 0.4))
        for su in (-1, 0, 1):
            for sv in (-1, 1):
                px, py = self.at(x, y, rz, su * w / 2, sv * 0.5)
                self.box(up, (px, py, h / 2), (0.08, 0.08, h), rz)
        levels = max(2, int(h / 1.4))
        for i in range(1, levels + 1):
            z = i * h / levels - 0.1
            for sv in (-1, 1):
                self.part(beam, x, y, rz, 0, sv * 0.5, z, (w, 0.06, 0.12))
        for i in range(levels):
            z0 = i * h / levels + (0.0 if i == 0 else -0.04)
            for su in (-1, 1):
                if r.random() < 0.2:
                    continue
                u = su * w / 4
                self.part(pallet, x, y, rz, u, 0, z0 + 0.07, (w / 2 - 0.2, 1.0, 0.12))
                cm = self.mat(r.choice(["plastic", "wood", "paint"]), color=r.choice([None, (0.7, 0.55, 0.35)]))
                ch = r.uniform(0.3, h / levels - 0.4)
                self.part(cm, x, y, rz, u, 0, z0 + 0.13 + ch / 2, (w / 2 - 0.3, 0.9, ch))

    def crates(self, x, y, n=None):
        r = self.rng
        card = self.mat("paint", color=(0.7, 0.55, 0.35))
        z = 0.0
        for _ in range(n or r.randint(1, 4)):
            s = r.uniform(0.3, 0.7)
            self.box(card if r.random() < 0.7 else self.mat("wood"), (x + r.uniform(-0.05, 0.05),
                     y + r.uniform(-0.05, 0.05), z + s / 2), (s, s * r.uniform(0.8, 1.2), s), r.uniform(-0.2, 0.2))
            z += s

    # -- exterior parts ------------------------------------------------------------------------
    def building(self, x, y, w, d, h, facing):
        """A block with a window grid on the side facing the street (glass, frames, sills,
        some windows lit), a door and a roof edge."""
        r = self.rng
        wallc = r.choice(["brick", "plaster", "concrete", "paint"])
        axis = "xz" if facing in (0, math.pi) else "yz"
        wall = self.mat(wallc, axis=axis)
        self.box(wall, (x, y, h / 2), (w, d, h))
        rz = facing
        # the facade's frame: u along it, v outwards
        fw = w if axis == "xz" else d
        off = (d if axis == "xz" else w) / 2
        glass = self.mat("window")
        frame = self.mat(r.choice(["paint", "metal", "wood"]))
        lit = self.mat("emission", color=blackbody(r.uniform(2600, 4000)))
        floors = max(1, int(h / 3.0))
        cols = max(1, int(fw / r.uniform(1.8, 3.0)))
        ww, wh = r.uniform(0.7, 1.4), r.uniform(1.0, 1.7)
        for f in range(floors):
            z = f * 3.0 + 1.6
            if z + wh / 2 > h - 0.3:
                break
            for c in range(cols):
                u = -fw / 2 + (c + 0.5) * fw / cols
                if f == 0 and c == cols // 2:  # the door
                    self.part(self.mat("wood"), x, y, rz, u, off + 0.02, 1.05, (1.0, 0.06, 2.1))
                    continue
                pane = lit if (self.night and r.random() < 0.4) else glass
                self.part(frame, x, y, rz, u, off + 0.01, z, (ww + 0.1, 0.04, wh + 0.1))
                self.part(pane, x, y, rz, u, off + 0.04, z, (ww, 0.03, wh))
                self.part(frame, x, y, rz, u, off + 0.08, z - wh / 2 - 0.05, (ww + 0.2, 0.12, 0.05))
        self.box(self.mat("concrete"), (x, y, h + 0.1), (w + 0.3, d + 0.3, 0.2))

    def car(self, x, y, rz):
        r = self.rng
        body = self.mat("painted")
        l, w = r.uniform(3.8, 4.8), r.uniform(1.7, 1.9)
        self.part(body, x, y, rz, 0, 0, 0.6, (l, w, 0.6))
        self.part(body, x, y, rz, -0.2, 0, 1.12, (l * 0.5, w * 0.9, 0.45))
        self.part(self.mat("glass", color=(0.3, 0.35, 0.4)), x, y, rz, -0.2, 0, 1.12, (l * 0.52, w * 0.86, 0.38))
        tyre, rim = self.mat("rubber"), self.mat("chrome")
        for su in (-1, 1):
            for sv in (-1, 1):
                px, py = self.at(x, y, rz, su * l * 0.32, sv * (w / 2 - 0.05))
                self.add("cyl", tyre, (px, py, 0.33), (0.66, 0.66, 0.22), (math.pi / 2, 0, rz))
                qx, qy = self.at(x, y, rz, su * l * 0.32, sv * (w / 2 + 0.06))
                self.add("cyl", rim, (qx, qy, 0.33), (0.36, 0.36, 0.02), (math.pi / 2, 0, rz))
        for su in (-1, 1):  # lights
            for sv in (-1, 1):
                m = self.mat("emission", color=(1.0, 0.9, 0.7) if su > 0 else (1.0, 0.05, 0.02)) \
                    if self.night else self.mat("plastic", color=(0.95, 0.95, 0.9) if su > 0 else (0.7, 0.05, 0.05))
                self.part(m, x, y, rz, su * l / 2, sv * (w / 2 - 0.3), 0.7, (0.03, 0.3, 0.12))

    def street_lamp(self, x, y, rz):
        m = self.mat("painted", color=(0.15, 0.17, 0.18))
        h = self.rng.uniform(4, 7)
        self.cyl(m, x, y, h / 2, 0.07, h)
        hx, hy = self.at(x, y, rz, 0, 0.8)
        self.part(m, x, y, rz, 0, 0.4, h, (0.06, 0.8, 0.06))
        self.box(self.mat("emission", color=blackbody(self.rng.uniform(2200, 4200))) if self.night
                 else self.mat("glass"), (hx, hy, h - 0.08), (0.3, 0.5, 0.08), rz)
        self.lamps.append((hx, hy, h - 0.2, "SPOT"))

    def tree(self, x, y, s=1.0):
        r = self.rng
        h = r.uniform(2.5, 7) * s
        self.cyl(self.mat("bark"), x, y, h / 2, r.uniform(0.1, 0.25) * s, h)
        leaf = self.mat("foliage")
        for _ in range(r.randint(4, 9)):
            rr = r.uniform(0.8, 2.0) * s
            a = r.uniform(0, 2 * math.pi)
            d = r.uniform(0, 1.2) * s
            self.add("sphere", leaf, (x + d * math.cos(a), y + d * math.sin(a), h + r.uniform(-0.8, 1.2) * s),
                     (2 * rr, 2 * rr, 2 * rr * r.uniform(0.6, 1.0)))
        self.blockers.append((x, y, 0.8 * s, 0))

    def bush(self, x, y):
        r = self.rng
        leaf = self.mat("foliage")
        for _ in range(r.randint(2, 5)):
            rr = r.uniform(0.3, 0.7)
            self.add("sphere", leaf, (x + r.uniform(-0.4, 0.4), y + r.uniform(-0.4, 0.4), rr * 0.8),
                     (2 * rr, 2 * rr, 1.6 * rr))

    def bench(self, x, y, rz):
        wood, iron = self.mat("wood"), self.mat("painted", color=(0.1, 0.12, 0.1))
        for i in range(5):  # slats: repeated thin structure
            self.part(wood, x, y, rz, 0, -0.2 + i * 0.1, 0.45, (1.6, 0.07, 0.03))
        for i in range(3):
            self.part(wood, x, y, rz, 0, -0.27, 0.6 + i * 0.12, (1.6, 0.03, 0.08))
        for su in (-1, 1):
            self.part(iron, x, y, rz, su * 0.7, 0, 0.22, (0.05, 0.5, 0.44))

    def fence(self, x0, y0, x1, y1):
        r = self.rng
        m = self.mat(r.choice(["wood", "painted", "metal"]))
        length = math.hypot(x1 - x0, y1 - y0)
        rz = math.atan2(y1 - y0, x1 - x0)
        n = int(length / r.uniform(0.12, 0.25))
        h = r.uniform(0.8, 1.6)
        for i in range(n + 1):
            t = i / max(1, n)
            self.box(m, (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t, h / 2), (0.04, 0.04, h), rz)
        for z in (0.2, h - 0.1):
            self.box(m, ((x0 + x1) / 2, (y0 + y1) / 2, z), (length, 0.03, 0.06), rz)

    def container(self, x, y, rz):
        m = self.mat("corrugated", axis="xz")
        self.part(m, x, y, rz, 0, 0, 1.3, (6.06, 2.44, 2.6))

    def rock(self, x, y, s):
        b = self.add("sphere", self.mat("concrete", color=(0.45, 0.43, 0.4)), (x, y, s * 0.3),
                     (s, s * self.rng.uniform(0.6, 1.3), s * self.rng.uniform(0.4, 0.8)))
        self.displace(b, 0.25 * s)
        self.blockers.append((x, y, s * 0.7, 0))

    # -- rooms -----------------------------------------------------------------------------------
    def room(self, w, d, h, floor_cls, wall_cls, windows=True):
        """Floor, four walls with windows (glass in frames) and a door, a ceiling, and outside
        the windows a ground and a few buildings, so they show something."""
        r = self.rng
        thick = 0.2
        self.box(self.mat(floor_cls), (0, 0, -0.05), (w + 0.4, d + 0.4, 0.1))
        wallc = r.choice([None] + PAINTS) if wall_cls in ("paint", "plaster") else None
        sides = [(-w / 2, -d / 2, w / 2, -d / 2), (w / 2, -d / 2, w / 2, d / 2),
                 (w / 2, d / 2, -w / 2, d / 2), (-w / 2, d / 2, -w / 2, -d / 2)]
        n_win_walls = r.choice([1, 1, 2, 2, 3]) if windows else 0
        win_walls = set(r.sample(range(4), n_win_walls))
        door_wall = r.randrange(4)
        glass, frame = self.mat("window"), self.mat(r.choice(["paint", "wood", "metal"]))
        for i, (x0, y0, x1, y1) in enumerate(sides):
            length = math.hypot(x1 - x0, y1 - y0)
            axis = "xz" if abs(y1 - y0) < 1e-6 else "yz"
            ops = []
            if i in win_walls:
                n = max(1, int(length / r.uniform(2.0, 4.0)))
                ww = min(length / n - 0.6, r.uniform(0.8, 2.2))
                z0 = r.uniform(0.5, 1.0)
                z1 = min(h - 0.25, z0 + r.uniform(1.0, 1.8))
                for k in range(n):
                    u = length * (k + 0.5) / n
                    ops.append((u - ww / 2, u + ww / 2, z0, z1))
            if i == door_wall:
                u = r.uniform(0.6, length - 1.6)
                if all(b < u - 0.2 or a > u + 1.1 for (a, b, _, _) in ops):
                    ops.append((u, u + 0.9, 0.0, 2.05))
            self.wall(self.mat(wall_cls, axis=axis, color=wallc), x0, y0, x1, y1, h, thick, ops)
            ux, uy = (x1 - x0) / length, (y1 - y0) / length
            rz = math.atan2(uy, ux)
            for (a, b, z0, z1) in ops:
                if z0 == 0.0:
                    continue
                um = (a + b) / 2
                cx, cy = x0 + ux * um, y0 + uy * um
                self.box(glass, (cx, cy, (z0 + z1) / 2), (b - a, 0.02, z1 - z0), rz)
                self.box(frame, (cx, cy, (z0 + z1) / 2), (0.05, thick + 0.02, z1 - z0), rz)
                self.box(frame, (cx, cy, z0 - 0.02), (b - a + 0.1, thick + 0.1, 0.04), rz)
        self.box(self.mat(r.choice(["plaster", "paint"]), color=(0.93, 0.93, 0.92)), (0, 0, h + 0.05),
                 (w + 0.4, d + 0.4, 0.1))
        self.ceiling = h
        self.free = (-w / 2 + 0.5, -d / 2 + 0.5, w / 2 - 0.5, d / 2 - 0.5)
        self.extent = max(w, d)
        self.box(self.mat(r.choice(["grass", "concrete", "asphalt"])), (0, 0, -0.25), (120, 120, 0.2))
        for _ in range(r.randint(1, 4)):
            a, dist = r.uniform(0, 2 * math.pi), r.uniform(max(w, d) + 4, 35)
            self.box(self.mat(r.choice(["brick", "plaster", "concrete"])), (dist * math.cos(a), dist * math.sin(a), 5),
                     (r.uniform(4, 10), r.uniform(4, 10), r.uniform(4, 14)), r.uniform(0, math.pi))
        if r.random() < 0.5:
            for _ in range(r.randint(1, 3)):
                a, dist = r.uniform(0, 2 * math.pi), r.uniform(max(w, d) / 2 + 2, 15)
                self.tree(dist * math.cos(a), dist * math.sin(a))

    def block_line(self, x0, y0, x1, y1, rad):
        """Keep key points `rad` away from the segment (x0, y0)-(x1, y1): circles along it."""
        n = max(1, int(math.hypot(x1 - x0, y1 - y0) / rad))
        for i in range(n + 1):
            t = i / n
            self.blockers.append((x0 + (x1 - x0) * t, y0 + (y1 - y0) * t, rad, 0))

    def along_walls(self, w, d, margin, count, fn):
        """Call fn(x, y, rz) for `count` spots along the walls, the object's back to the wall
        (its local -v axis), away from doors and the other spots."""
        r = self.rng
        spots = []
        for _ in range(count * 6):
            if len(spots) >= count:
                break
            side = r.randrange(4)
            if side in (0, 2):
                x = r.uniform(-w / 2 + 0.8, w / 2 - 0.8)
                y = (-d / 2 + margin) if side == 0 else (d / 2 - margin)
                rz = 0.0 if side == 0 else math.pi
            else:
                y = r.uniform(-d / 2 + 0.8, d / 2 - 0.8)
                x = (w / 2 - margin) if side == 1 else (-w / 2 + margin)
                rz = math.pi / 2 if side == 1 else -math.pi / 2
            if any(math.hypot(x - sx, y - sy) < 1.3 for (sx, sy) in spots):
                continue
            spots.append((x, y))
            fn(x, y, rz)
            self.blockers.append((x, y, 0.9, 0))
        return spots

    def furnish(self, kind, w, d, h):
        r = self.rng
        if kind == "living":
            sx, sy = r.uniform(-w / 4, w / 4), -d / 2 + 0.6
            self.sofa(sx, sy, 0.0)
            self.table(sx, sy + 1.3, 0.0, w=1.0, d=0.55, h=0.42)
            self.rug(sx, sy + 1.2, 0.0, r.uniform(1.8, 3.0), r.uniform(1.4, 2.2))
            self.blockers += [(sx, sy, 1.3, 0), (sx, sy + 1.3, 0.7, 0)]
            self.along_walls(w, d, 0.25, r.randint(1, 3), lambda x, y, rz: self.shelf(x, y, rz))
            self.along_walls(w, d, 0.3, r.randint(1, 2), lambda x, y, rz: self.plant(x, y, r.uniform(0.8, 1.6)))
            self.along_walls(w, d, 0.3, 1, lambda x, y, rz: self.floor_lamp(x, y))
            self.along_walls(w, d, 0.12, r.randint(0, 2), lambda x, y, rz: self.radiator(x, y, rz, r.uniform(0.6, 1.4)))
        elif kind == "kitchen":
            self.counter(0, -d / 2 + 0.3, 0.0, w - 0.8)
            tx, ty = r.uniform(-w / 5, w / 5), r.uniform(0, d / 5)
            self.table(tx, ty, r.uniform(0, 0.3))
            for k in range(r.randint(2, 4)):
                a = k * math.pi / 2 + r.uniform(-0.2, 0.2)
                cx, cy = tx + 0.8 * math.cos(a), ty + 0.6 * math.sin(a)
                self.chair(cx, cy, a + math.pi / 2)
            self.blockers.append((tx, ty, 1.0, 0))
            self.block_line(-w / 2, -d / 2 + 0.3, w / 2, -d / 2 + 0.3, 0.5)
            self.along_walls(w, d, 0.25, 1, lambda x, y, rz: self.cabinet(x, y, rz))
            self.along_walls(w, d, 0.3, r.randint(0, 1), lambda x, y, rz: self.plant(x, y))
        elif kind == "office":
            rows = max(1, int(d / 2.4) - 1)
            cols = max(1, int(w / 2.0))
            for i in range(rows):
                for j in range(cols):
                    if r.random() < 0.85:
                        x = -w / 2 + (j + 0.5) * w / cols
                        y = -d / 2 + 1.2 + i * 2.4
                        self.desk(x, y, 0.0)
                        self.blockers.append((x, y + 0.3, 1.0, 0))
            self.along_walls(w, d, 0.25, r.randint(1, 3), lambda x, y, rz: self.cabinet(x, y, rz))
            self.along_walls(w, d, 0.3, r.randint(1, 3), lambda x, y, rz: self.plant(x, y, 1.3))
        elif kind == "bedroom":
            self.bed(r.uniform(-w / 5, w / 5), -d / 2 + 1.1, 0.0)
            self.blockers.append((0, -d / 2 + 1.1, 1.4, 0))
            for su in (-1, 1):
                x = su * 1.2
                self.cabinet(x, -d / 2 + 0.3, 0.0)
                self.table_lamp(x, -d / 2 + 0.3, 0.6)
            self.along_walls(w, d, 0.3, 1, lambda x, y, rz: self.cabinet(x, y, rz))
            self.rug(0, 0, r.uniform(0, 0.4), r.uniform(1.2, 2.0), r.uniform(0.8, 1.5))
        elif kind == "classroom":
            rows, cols = max(1, int(d / 1.4) - 2), max(1, int(w / 1.4))
            for i in range(rows):
                for j in range(cols):
                    x = -w / 2 + (j + 0.5) * w / cols
                    y = -d / 2 + 2.2 + i * 1.3
                    self.table(x, y, 0.0, w=1.1, d=0.55)
                    self.chair(x, y + 0.5, math.pi)
                    self.blockers.append((x, y, 0.7, 0))
            self.part(self.mat("paint", color=(0.1, 0.25, 0.15)), 0, -d / 2 + 0.11, 0, 0, 0, 1.5, (min(4, w - 1), 0.02, 1.2))
        elif kind == "warehouse":
            rows = max(1, int(w / 3.6))
            for j in range(rows):
                x = -w / 2 + 1.4 + j * 3.6
                if x > w / 2 - 1.0:
                    break
                self.rack(x, 0, math.pi / 2, min(d - 4, r.uniform(5, 12)), min(h - 0.8, r.uniform(3, 6)))
                self.block_line(x, -d / 2, x, d / 2, 0.9)
            for _ in range(r.randint(2, 6)):
                self.crates(r.uniform(-w / 2 + 1, w / 2 - 1), r.uniform(-d / 2 + 1, d / 2 - 1))
        elif kind == "shop":
            for j in range(max(1, int(w / 2.5))):
                x = -w / 2 + 1.2 + j * 2.5
                if x > w / 2 - 1:
                    break
                self.shelf(x, 0, math.pi / 2, w=min(d - 3, r.uniform(3, 6)), h=r.uniform(1.4, 2.0), d=0.6)
                self.block_line(x, -d / 2, x, d / 2, 0.6)
            self.counter(0, d / 2 - 0.5, math.pi, min(3, w - 1))
        elif kind == "hallway":
            n = int(max(w, d) / 3)
            for k in range(n):
                if r.random() < 0.5:
                    self.along_walls(w, d, 0.12, 1, lambda x, y, rz: self.frame_on_wall(x, y, rz, r.uniform(1.3, 1.7)))
            self.along_walls(w, d, 0.3, r.randint(1, 3), lambda x, y, rz: self.plant(x, y))
            self.along_walls(w, d, 0.12, r.randint(0, 2), lambda x, y, rz: self.radiator(x, y, rz, 1.0))
        if kind in ("living", "bedroom", "office", "kitchen"):
            self.along_walls(w, d, 0.12, r.randint(1, 3),
                             lambda x, y, rz: self.frame_on_wall(x, y, rz, r.uniform(1.3, 1.8)))
        # ceiling fixtures: flat panels or pendants, on or off with the light
        n = max(1, int(w * d / r.uniform(8, 16)))
        for _ in range(n):
            x, y = r.uniform(-w / 2 + 0.8, w / 2 - 0.8), r.uniform(-d / 2 + 0.8, d / 2 - 0.8)
            self.lamps.append((x, y, h - 0.08, "CEILING"))

    # -- exteriors -------------------------------------------------------------------------------
    def exterior(self, kind):
        r = self.rng
        self.ceiling = None
        if kind == "street":
            sw, length = r.uniform(8, 16), r.uniform(40, 70)
            self.box(self.mat("asphalt"), (0, 0, -0.05), (sw, length + 40, 0.1))
            paint = self.mat("paint", color=(0.9, 0.9, 0.85))
            for k in range(int(length / 4)):  # lane markings
                self.box(paint, (0, -length / 2 + k * 4, 0.002), (0.15, 2.0, 0.01))
            for side in (-1, 1):
                self.box(self.mat("tiles" if r.random() < 0.5 else "concrete"), (side * (sw / 2 + 1.5), 0, 0.08),
                         (3.0, length + 40, 0.16))
                y = -length / 2
                while y < length / 2:
                    bw, bd, bh = r.uniform(6, 14), r.uniform(8, 14), r.uniform(4, 22)
                    self.building(side * (sw / 2 + 3 + bd / 2), y + bw / 2, bd, bw - r.uniform(0, 0.6), bh,
                                  facing_x(side))
                    y += bw
                for k in range(int(length / r.uniform(10, 16))):
                    ly = -length / 2 + 5 + k * 13
                    self.street_lamp(side * (sw / 2 + 0.5), ly, math.pi / 2 if side > 0 else -math.pi / 2)
                    if r.random() < 0.5:
                        self.tree(side * (sw / 2 + 2.0), ly + 6, 0.8)
            for _ in range(r.randint(2, 8)):
                side = r.choice([-1, 1])
                self.car(side * (sw / 2 - 1.2), r.uniform(-length / 2, length / 2), math.pi / 2 + r.uniform(-0.05, 0.05))
            self.free = (-sw / 2 + 2.5, -length / 2 + 3, sw / 2 - 2.5, length / 2 - 3)
            self.extent = length
        elif kind in ("park", "forest"):
            size = r.uniform(20, 40) if kind == "park" else r.uniform(14, 28)
            self.box(self.mat("grass"), (0, 0, -0.05), (size * 2, size * 2, 0.1))
            if kind == "park":
                path = self.mat(r.choice(["tiles", "concrete", "asphalt"]))
                self.box(path, (0, 0, 0.01), (r.uniform(2, 4), size * 2, 0.02))
                self.box(path, (0, 0, 0.011), (size * 2, r.uniform(2, 4), 0.02))
                for _ in range(r.randint(5, 14)):
                    self.tree(r.uniform(-size / 2, size / 2), r.uniform(-size / 2, size / 2))
                for _ in range(r.randint(6, 20)):
                    self.bush(r.uniform(-size / 2, size / 2), r.uniform(-size / 2, size / 2))
                for _ in range(r.randint(2, 6)):
                    bx, by = r.uniform(-size / 3, size / 3), r.choice([-2.5, 2.5])
                    self.bench(bx, by, 0.0 if by < 0 else math.pi)
                    self.blockers.append((bx, by, 1.0, 0))
                for k in range(r.randint(2, 6)):
                    self.street_lamp(r.choice([-1.8, 1.8]), -size / 2 + k * size / 3, 0.0)
                if r.random() < 0.6:
                    e = size / 2
                    self.fence(-e, -e, e, -e)
                self.free = (-size / 3, -size / 3, size / 3, size / 3)
            else:
                for _ in range(int(4 * size * size / r.uniform(12, 25))):
                    x, y = r.uniform(-size, size), r.uniform(-size, size)
                    self.tree(x, y, r.uniform(0.8, 1.5))
                for _ in range(r.randint(3, 10)):
                    self.rock(r.uniform(-size / 2, size / 2), r.uniform(-size / 2, size / 2), r.uniform(0.4, 2))
                for _ in range(r.randint(5, 15)):
                    self.bush(r.uniform(-size / 2, size / 2), r.uniform(-size / 2, size / 2))
                for _ in range(r.randint(0, 4)):  # fallen logs
                    x, y, a = r.uniform(-size / 3, size / 3), r.uniform(-size / 3, size / 3), r.uniform(0, 3)
                    self.add("cyl", self.mat("bark"), (x, y, 0.2), (0.4, 0.4, r.uniform(2, 5)), (math.pi / 2, 0, a))
                    self.blockers.append((x, y, 1.5, 0))
                self.free = (-size / 3, -size / 3, size / 3, size / 3)
            self.extent = size
        elif kind in ("parking", "yard"):
            size = r.uniform(25, 45) if kind == "parking" else r.uniform(14, 28)
            self.box(self.mat("asphalt" if kind == "parking" else "concrete"), (0, 0, -0.05), (size * 2, size * 2, 0.1))
            for side in (-1, 1):
                bw = r.uniform(10, 25)
                self.building(side * (size / 2 + 4), r.uniform(-5, 5), 8, bw, r.uniform(5, 15),
                              facing_x(side))
            if kind == "parking":
                paint = self.mat("paint", color=(0.92, 0.92, 0.9))
                for row in (-1, 1):
                    for k in range(int(size / 2.6)):
                        x = -size / 2 + k * 2.6
                        self.box(paint, (x, row * 6, 0.002), (0.12, 5.0, 0.01))
                        if r.random() < 0.6:
                            self.car(x + 1.3, row * 6, math.pi / 2 + r.uniform(-0.05, 0.05))
                for k in range(r.randint(2, 5)):
                    self.street_lamp(-size / 2 + k * size / 4, 0, 0.0)
                self.free = (-size / 2.5, -3.0, size / 2.5, 3.0)
            else:
                for _ in range(r.randint(3, 8)):
                    x, y = r.uniform(-size / 2, size / 2), r.uniform(-size / 2, size / 2)
                    self.container(x, y, r.choice([0, math.pi / 2]) + r.uniform(-0.1, 0.1))
                    self.blockers.append((x, y, 3.5, 0))
                for _ in range(r.randint(6, 16)):
                    x, y = r.uniform(-size / 2, size / 2), r.uniform(-size / 2, size / 2)
                    self.crates(x, y)
                    self.blockers.append((x, y, 0.6, 0))
                if r.random() < 0.7:
                    e = size / 2
                    self.fence(-e, e, e, e)
                for k in range(r.randint(1, 4)):
                    self.street_lamp(r.uniform(-size / 2, size / 2), r.uniform(-size / 2, size / 2), r.uniform(0, 6))
                self.free = (-size / 3, -size / 3, size / 3, size / 3)
            self.extent = size

    # -- light -----------------------------------------------------------------------------------
    def world(self, sun_elev_deg=None, sky_strength=0.2, sun_energy=3.0, overcast=None, night=False):
        """Sky (+ sun lamp), a flat overcast, or a dark night sky."""
        r = self.rng
        world = bpy.data.worlds.new("world")
        world.use_nodes = True
        self.scene.world = world
        nt = world.node_tree
        bg = nt.nodes.get("Background")
        if night:
            bg.inputs["Color"].default_value = (0.01, 0.015, 0.04, 1)
            bg.inputs["Strength"].default_value = r.uniform(0.0, 0.3)
            return
        if overcast is not None:
            bg.inputs["Color"].default_value = (overcast, overcast, overcast * 1.05, 1)
            bg.inputs["Strength"].default_value = r.uniform(0.5, 2.0)
            return
        sky = nt.nodes.new("ShaderNodeTexSky")
        sky.sky_type = "MULTIPLE_SCATTERING"
        elev = math.radians(sun_elev_deg)
        rot = r.uniform(0, 2 * math.pi)
        sky.sun_elevation, sky.sun_rotation = elev, rot
        sky.sun_disc = False
        nt.links.new(sky.outputs["Color"], bg.inputs["Color"])
        bg.inputs["Strength"].default_value = sky_strength
        sun = bpy.data.lights.new("sun", "SUN")
        sun.energy = sun_energy
        sun.angle = math.radians(r.uniform(0.5, 3))
        sun.color = blackbody(r.uniform(4500, 6000) if sun_elev_deg > 20 else r.uniform(2200, 3500))
        o = bpy.data.objects.new("sun", sun)
        d = Vector((math.cos(elev) * math.sin(rot), -math.cos(elev) * math.cos(rot), math.sin(elev)))
        o.rotation_euler = (-d).to_track_quat("-Z", "Y").to_euler()
        self.scene.collection.objects.link(o)

    def light(self, lighting):
        r = self.rng
        on = lighting in ("evening", "night", "dusk")
        if lighting == "day":
            self.world(r.uniform(15, 70), r.uniform(0.3, 1.0), r.uniform(3, 6))
        elif lighting == "bounce":  # low sky light; the sun through the windows does the work
            self.world(r.uniform(10, 40), r.uniform(0.05, 0.15), r.uniform(4, 8))
        elif lighting == "evening":
            self.world(r.uniform(1, 6), r.uniform(0.02, 0.1), r.uniform(0.3, 1.5))
        elif lighting == "sun":
            self.world(r.uniform(10, 75), r.uniform(0.15, 0.4), r.uniform(2, 6))
        elif lighting == "overcast":
            self.world(overcast=r.uniform(0.6, 1.0))
        elif lighting == "dusk":
            self.world(r.uniform(0.5, 5), r.uniform(0.05, 0.2), r.uniform(0.5, 2))
        else:
            self.world(night=True)
        if not on and lighting != "overcast":
            on = r.random() < 0.2  # lamps on by day now and then
        warm = blackbody(r.uniform(2400, 4500))
        for i, (x, y, z, kind) in enumerate(self.lamps):
            if kind == "CEILING":
                panel = r.random() < 0.6
                if panel:
                    self.box(self.mat("emission", color=warm) if on else self.mat("paint", color=(0.95, 0.95, 0.95)),
                             (x, y, z + 0.04), (0.6, 0.6, 0.03))
                else:
                    self.cyl(self.mat("metal"), x, y, z - 0.3, 0.01, 0.7)
                    self.add("sphere", self.mat("emission", color=warm) if on else self.mat("glass"),
                             (x, y, z - 0.7), (0.25, 0.25, 0.25))
                if not on:
                    continue
                li = bpy.data.lights.new(f"lamp{i}", "AREA" if panel else "POINT")
                li.energy = r.uniform(40, 200)
                if panel:
                    li.size = 0.55
                li.color = warm
                o = bpy.data.objects.new(f"lamp{i}", li)
                o.location = (x, y, z - (0.02 if panel else 0.95))  # below the pendant's globe
            else:
                if not on:
                    continue
                li = bpy.data.lights.new(f"lamp{i}", kind)
                li.color = warm
                li.energy = r.uniform(20, 120) if kind == "POINT" else r.uniform(300, 2000)
                if kind == "SPOT":
                    li.spot_size = math.radians(r.uniform(70, 120))
                    li.spot_blend = 0.5
                if hasattr(li, "shadow_soft_size"):
                    li.shadow_soft_size = 0.08
                o = bpy.data.objects.new(f"lamp{i}", li)
                o.location = (x, y, z)
            self.scene.collection.objects.link(o)

    # -- the scene -------------------------------------------------------------------------------
    def build(self, scene, n_points, heights, min_height=0.3, max_height=1.7):
        """Build the scene into ``scene`` and return ``(points, info)``, as RandomScene.build:
        ``n_points`` key points ``(x, y, ground_z, [heights])`` whose camera positions at every
        height (robot to eye height by default) are free of geometry, checked by ray casts."""
        self.scene = scene
        r = self.rng
        kind = r.choices(KINDS, KIND_WEIGHTS)[0]
        self.kind = kind
        interior = kind in INTERIORS
        lighting = (r.choices(INTERIOR_LIGHTS, [35, 20, 25, 20]) if interior else
                    r.choices(EXTERIOR_LIGHTS, [40, 25, 20, 15]))[0]
        self.night = lighting in ("night", "dusk", "evening")
        floors = {"living": ["planks", "wood", "tiles"], "kitchen": ["tiles", "planks"], "office": ["concrete", "planks", "tiles"],
                  "bedroom": ["planks", "wood"], "classroom": ["tiles", "planks"], "warehouse": ["concrete"],
                  "shop": ["tiles", "concrete"], "hallway": ["tiles", "planks", "marble"]}
        if interior:
            if kind == "warehouse":
                w, d, h = r.uniform(12, 24), r.uniform(12, 24), r.uniform(5, 8)
            elif kind == "hallway":
                w, d, h = r.uniform(1.8, 3.0), r.uniform(8, 18), r.uniform(2.5, 3.2)
                if r.random() < 0.5:
                    w, d = d, w
            elif kind in ("classroom", "shop", "office"):
                w, d, h = r.uniform(6, 12), r.uniform(6, 12), r.uniform(2.7, 3.6)
            else:
                w, d, h = r.uniform(3.5, 7), r.uniform(3.5, 7), r.uniform(2.4, 3.0)
            wall_cls = r.choice(["paint", "paint", "plaster", "brick", "tiles" if kind == "kitchen" else "plaster"])
            if kind == "warehouse":
                wall_cls = r.choice(["concrete", "brick", "corrugated"])
            self.room(w, d, h, r.choice(floors[kind]), wall_cls, windows=True)
            self.furnish(kind, w, d, h)
        else:
            self.exterior(kind)
        x0, y0, x1, y1 = self.free
        keep = max(4, 2 * n_points)
        cands = [(r.uniform(x0, x1), r.uniform(y0, y1), 0.0) for _ in range(12 * keep)]
        # points clear of the furniture's footprints first; in a small, full room the rest
        # (the ray casts below still keep every camera 0.25 m from any surface)
        roomy = [all(math.hypot(c[0] - bx, c[1] - by) > br + 0.35 for (bx, by, br, _) in self.blockers)
                 for c in cands]
        cands = [c for c, ok in zip(cands, roomy) if ok] + [c for c, ok in zip(cands, roomy) if not ok]
        self.light(lighting)
        hmax = max_height if self.ceiling is None else min(max_height, self.ceiling - 0.3)
        hmin = min(min_height, hmax)
        hs = ([hmin] if heights == 1 else
              [hmin + i * (hmax - hmin) / (heights - 1) for i in range(heights)])
        bpy.context.view_layer.update()
        deps = bpy.context.evaluated_depsgraph_get()
        points = []
        for (px, py, _) in cands:
            if len(points) == n_points:
                break
            ground = self.ground(deps, px, py)
            if ground is None or ground > 0.3:  # on the floor or the street, not on a table or a tree
                continue
            if all(self.clear(deps, Vector((px, py, ground + hh))) for hh in hs):
                points.append((px, py, ground, hs))
        info = dict(layout=kind, lighting=lighting, materials=len(self.mats),
                    objects=len(scene.collection.objects), ceiling=self.ceiling)
        return points, info

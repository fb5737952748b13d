"""The randomized scene family of ``render_cycles.py --family random``.

Every scene is built from scratch with the ``bpy.data`` API (no ``bpy.ops``), deterministically
from ``(seed, scene_id)``, and draws from a wide space on purpose: the point is a distribution of
scenes that a denoiser cannot memorise, not a look.

* layouts: a closed room with windows and a door, a corridor, an open courtyard, a street
  between blocks, open terrain; ceilings or open sky;
* geometry: boxes, slabs, cylinders, spheres, tori, stairs, columns, arches, thin poles and
  railings, clutter at three scales, subdivided + displaced blobs and terrain, objects in the
  near field of the camera;
* materials (Principled BSDF): base colour from the full gamut (grey and saturated, dark and
  bright), roughness 0..1, metallic, glass, clear coat, sheen, emission; procedural textures
  (checker, brick, noise, voronoi, wave, gradient, magic) on colour, roughness and bump, at
  random scales and colour pairs; every material writes its true roughness to the
  ``Roughness`` AOV;
* light: sun + sky at a random elevation and strength, flat overcast, night lit only by lamps,
  point / spot / area lights at random colour temperatures and powers, emissive panels and
  objects, a bright window in a dark room.

``RandomScene(seed, scene_id).build(scene)`` fills ``scene`` (after ``clear_scene``) and returns
the key points: ground positions with the camera heights that are free of geometry there.
"""

from __future__ import annotations

import colorsys
import math
import random

import bpy  # type: ignore
from mathutils import Vector  # type: ignore

LAYOUTS = ["room", "corridor", "courtyard", "street", "terrain"]
LIGHTINGS = ["sun", "overcast", "night", "window"]
PATTERNS = ["checker", "brick", "noise", "voronoi", "wave", "gradient", "magic"]


def clear_scene(scene):
    """Remove every object and data block a previous scene build made (bpy.data only)."""
    for o in list(scene.collection.objects):
        scene.collection.objects.unlink(o)
    ids = []
    for coll in (bpy.data.objects, bpy.data.meshes, bpy.data.materials, bpy.data.lights,
                 bpy.data.textures, bpy.data.worlds, bpy.data.cameras):
        ids.extend(coll)
    if ids:
        bpy.data.batch_remove(ids)


def socket(sockets, identifier):
    """A node socket by its unique identifier (names repeat across a node's data types)."""
    for s in sockets:
        if s.identifier == identifier:
            return s
    raise KeyError(identifier)


def set_roughness(nodes, links, bsdf, rough, rough_out=None):
    """The BSDF's roughness — the socket ``rough_out`` (a texture's) or the constant ``rough`` —
    also written to the ``Roughness`` AOV, the pass the dataset reads as true roughness."""
    aov = nodes.new("ShaderNodeOutputAOV")
    aov.aov_name = "Roughness"
    if rough_out is not None:
        links.new(rough_out, bsdf.inputs["Roughness"])
        links.new(rough_out, aov.inputs["Value"])
    else:
        bsdf.inputs["Roughness"].default_value = rough
        aov.inputs["Value"].default_value = rough


def blackbody(kelvin):
    """Linear RGB of a black body, normalised to max 1 (Tanner Helland's fit, sRGB -> linear)."""
    t = kelvin / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * math.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * math.log(t - 10) - 305.0447927307)
    c = [min(max(v / 255.0, 0.0), 1.0) ** 2.2 for v in (r, g, b)]
    m = max(c)
    return tuple(v / m for v in c)


# ------------------------------------------------------------------------------------------
# Mesh primitives (unit size, centred; objects scale them)
# ------------------------------------------------------------------------------------------

def _box_geom():
    v = [(x, y, z) for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)]
    f = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
    return v, f, False


def _cyl_geom(n=20):
    v, f = [], []
    for z in (-0.5, 0.5):
        for i in range(n):
            a = 2 * math.pi * i / n
            v.append((0.5 * math.cos(a), 0.5 * math.sin(a), z))
    for i in range(n):
        j = (i + 1) % n
        f.append((i, j, n + j, n + i))
    f.append(tuple(reversed(range(n))))
    f.append(tuple(range(n, 2 * n)))
    return v, f, True


def _sphere_geom(nu=20, nv=10):
    v = [(0, 0, -0.5)]
    for j in range(1, nv):
        th = math.pi * j / nv - math.pi / 2
        for i in range(nu):
            ph = 2 * math.pi * i / nu
            v.append((0.5 * math.cos(th) * math.cos(ph), 0.5 * math.cos(th) * math.sin(ph), 0.5 * math.sin(th)))
    v.append((0, 0, 0.5))
    top = len(v) - 1
    f = [(0, 1 + (i + 1) % nu, 1 + i) for i in range(nu)]
    for j in range(nv - 2):
        a, b = 1 + j * nu, 1 + (j + 1) * nu
        for i in range(nu):
            k = (i + 1) % nu
            f.append((a + i, a + k, b + k, b + i))
    last = 1 + (nv - 2) * nu
    f += [(last + i, last + (i + 1) % nu, top) for i in range(nu)]
    return v, f, True


def _torus_geom(n=24, m=10, minor=0.3, arc=2 * math.pi):
    """Torus of major radius 1 (an arch when arc = pi: the half above the XY... XZ plane)."""
    closed = arc >= 2 * math.pi - 1e-6
    nn = n if closed else n + 1
    v, f = [], []
    for i in range(nn):
        a = arc * i / n
        for j in range(m):
            b = 2 * math.pi * j / m
            r = 1 + minor * math.cos(b)
            v.append((r * math.cos(a), minor * math.sin(b), r * math.sin(a)))
    for i in range(n):
        i2 = (i + 1) % nn
        for j in range(m):
            j2 = (j + 1) % m
            f.append((i * m + j, i * m + j2, i2 * m + j2, i2 * m + j))
    return v, f, True


def _grid_geom(n=40):
    v = [(x / n - 0.5, y / n - 0.5, 0.0) for y in range(n + 1) for x in range(n + 1)]
    f = [(y * (n + 1) + x, y * (n + 1) + x + 1, (y + 1) * (n + 1) + x + 1, (y + 1) * (n + 1) + x)
         for y in range(n) for x in range(n)]
    return v, f, True


GEOMS = {"box": _box_geom, "cyl": _cyl_geom, "sphere": _sphere_geom, "torus": _torus_geom,
         "arch": lambda: _torus_geom(n=16, m=8, minor=0.15, arc=math.pi), "grid": _grid_geom}


class RandomScene:
    def __init__(self, seed: int, scene_id: int):
        # str seeds are hashed with SHA-512: the same on every machine and Python run
        self.rng = random.Random(f"lightspeed-random:{seed}:{scene_id}")
        self.scene_id = scene_id
        self.meshes = {}
        self.mats = []
        self.n = 0
        self.blockers = []  # (x, y, radius) footprints that key points keep clear of
        self.free = None  # (x0, y0, x1, y1): where key points may stand
        self.ceiling = None  # height of a ceiling over the free area, if any

    # -- building blocks ----------------------------------------------------------------------
    def mesh(self, kind, mat):
        key = (kind, mat.name)
        if key not in self.meshes:
            v, f, smooth = GEOMS[kind]()
            me = bpy.data.meshes.new(f"{kind}.{mat.name}")
            me.from_pydata(v, [], f)
            if smooth:
                me.polygons.foreach_set("use_smooth", [True] * len(me.polygons))
            me.materials.append(mat)
            self.meshes[key] = me
        return self.meshes[key]

    def add(self, kind, mat, loc, size, rot=(0, 0, 0)):
        self.n += 1
        o = bpy.data.objects.new(f"o{self.n}", self.mesh(kind, mat))
        o.location = loc
        o.scale = size
        o.rotation_euler = rot
        self.scene.collection.objects.link(o)
        return o

    def box(self, mat, center, size, rotz=0.0):
        return self.add("box", mat, center, size, (0, 0, rotz))

    def color(self, bright=(0.02, 0.9)):
        r = self.rng
        h = r.random()
        s = 0.0 if r.random() < 0.25 else r.random() ** 0.7
        v = r.uniform(*bright)
        return tuple(c ** 2.2 for c in colorsys.hsv_to_rgb(h, s, v))  # sRGB-ish -> linear

    def material(self, kind=None):
        """A random Principled BSDF; `kind` forces one of plain / metal / glass / coat / sheen /
        emission. Textures drive colour, roughness and bump; the roughness goes to the AOV."""
        r = self.rng
        if kind is None:
            kind = r.choices(["plain", "metal", "glass", "coat", "sheen", "emission"],
                             [45, 15, 7, 12, 10, 3])[0]
        m = bpy.data.materials.new(f"m{len(self.mats)}")
        m.use_nodes = True
        nodes, links = m.node_tree.nodes, m.node_tree.links
        bsdf = nodes.get("Principled BSDF")
        c1 = self.color()
        rough = r.random() if kind != "glass" else r.uniform(0.0, 0.2)
        bsdf.inputs["Metallic"].default_value = 1.0 if kind == "metal" else 0.0
        if kind == "metal":
            c1 = self.color((0.4, 1.0))
            rough = r.random() ** 1.5
        if kind == "glass":
            bsdf.inputs["Transmission Weight"].default_value = 1.0
            bsdf.inputs["IOR"].default_value = r.uniform(1.3, 1.6)
            c1 = self.color((0.7, 1.0))
        if kind == "coat":
            bsdf.inputs["Coat Weight"].default_value = r.uniform(0.5, 1.0)
            bsdf.inputs["Coat Roughness"].default_value = r.uniform(0.0, 0.2)
        if kind == "sheen":
            bsdf.inputs["Sheen Weight"].default_value = r.uniform(0.3, 1.0)
            bsdf.inputs["Sheen Tint"].default_value = (*self.color((0.5, 1.0)), 1)
        if kind == "emission":
            bsdf.inputs["Emission Color"].default_value = (*self.color((0.6, 1.0)), 1)
            bsdf.inputs["Emission Strength"].default_value = r.uniform(2, 30)
        rough_out = None
        if kind != "emission" and r.random() < 0.6:
            pat = r.choice(PATTERNS)
            fac = self.pattern(nodes, links, pat)
            c2 = self.color()
            mix = nodes.new("ShaderNodeMix")
            mix.data_type = "RGBA"
            # by identifier: the Mix node has a Float, a Vector and a Color socket named "A"
            # (and "B", "Result"), and only the Color ones are live for RGBA
            socket(mix.inputs, "A_Color").default_value = (*c1, 1)
            socket(mix.inputs, "B_Color").default_value = (*c2, 1)
            links.new(fac, socket(mix.inputs, "Factor_Float"))
            links.new(socket(mix.outputs, "Result_Color"), bsdf.inputs["Base Color"])
            if r.random() < 0.5:
                mr = nodes.new("ShaderNodeMapRange")
                lo, hi = sorted((r.random(), r.random()))
                mr.inputs["To Min"].default_value = lo
                mr.inputs["To Max"].default_value = hi
                links.new(fac, mr.inputs["Value"])
                rough_out = mr.outputs["Result"]
            if r.random() < 0.4:
                bump = nodes.new("ShaderNodeBump")
                bump.inputs["Strength"].default_value = r.uniform(0.1, 0.8)
                links.new(fac, bump.inputs["Height"])
                links.new(bump.outputs["Normal"], bsdf.inputs["Normal"])
        else:
            bsdf.inputs["Base Color"].default_value = (*c1, 1)
        set_roughness(nodes, links, bsdf, rough, rough_out)
        self.mats.append(m)
        return m

    def pattern(self, nodes, links, pat):
        """A procedural texture on world position (no stretching on scaled objects); returns its
        scalar output socket."""
        r = self.rng
        geo = nodes.new("ShaderNodeNewGeometry")
        node = {"checker": "ShaderNodeTexChecker", "brick": "ShaderNodeTexBrick",
                "noise": "ShaderNodeTexNoise", "voronoi": "ShaderNodeTexVoronoi",
                "wave": "ShaderNodeTexWave", "gradient": "ShaderNodeTexGradient",
                "magic": "ShaderNodeTexMagic"}[pat]
        t = nodes.new(node)
        vec = geo.outputs["Position"]
        if pat == "gradient":  # a gradient repeating every few metres
            mp = nodes.new("ShaderNodeMapping")
            mp.inputs["Scale"].default_value = (r.uniform(0.1, 1),) * 3
            mp.inputs["Rotation"].default_value = (r.uniform(0, 3), r.uniform(0, 3), r.uniform(0, 3))
            links.new(vec, mp.inputs["Vector"])
            fr = nodes.new("ShaderNodeVectorMath")
            fr.operation = "FRACTION"
            links.new(mp.outputs["Vector"], fr.inputs[0])
            vec = fr.outputs["Vector"]
        links.new(vec, t.inputs["Vector"])
        if "Scale" in t.inputs:
            t.inputs["Scale"].default_value = math.exp(r.uniform(math.log(0.3), math.log(12)))
        out = t.outputs["Distance"] if pat == "voronoi" else t.outputs["Factor" if "Factor" in t.outputs else "Fac"]
        return out

    # -- layouts -------------------------------------------------------------------------------
    def wall(self, mat, x0, y0, x1, y1, h, thick, openings=()):
        """A straight wall from (x0, y0) to (x1, y1) with rectangular openings (u0, u1, z0, z1)
        along it (u in metres from the start)."""
        length = math.hypot(x1 - x0, y1 - y0)
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        rot = math.atan2(uy, ux)

        def piece(u0, u1, z0, z1):
            if u1 - u0 < 1e-3 or z1 - z0 < 1e-3:
                return
            u = (u0 + u1) / 2
            self.box(mat, (x0 + ux * u, y0 + uy * u, (z0 + z1) / 2), (u1 - u0, thick, z1 - z0), rot)

        u = 0.0
        for (a, b, z0, z1) in sorted(openings):
            piece(u, a, 0, h)
            piece(a, b, 0, z0)
            piece(a, b, z1, h)
            u = b
        piece(u, length, 0, h)

    def openings(self, length, h, door_ok=True):
        r = self.rng
        ops, u = [], r.uniform(0.3, 1.5)
        while u < length - 1.2:
            w = r.uniform(0.6, 2.4)
            if u + w > length - 0.3:
                break
            if door_ok and r.random() < 0.2:
                ops.append((u, u + min(w, 1.2), 0.0, min(2.1, h - 0.2)))
                door_ok = False
            elif r.random() < 0.7:
                z0 = r.uniform(0.4, 1.2)
                ops.append((u, u + w, z0, min(h - 0.2, z0 + r.uniform(0.8, 2.0))))
            u += w + r.uniform(0.4, 2.5)
        return ops

    def layout_room(self, corridor=False):
        r = self.rng
        if corridor:
            w, d = r.uniform(1.8, 3.5), r.uniform(10, 24)
            if r.random() < 0.5:
                w, d = d, w
        else:
            w, d = r.uniform(4, 12), r.uniform(4, 12)
        h = r.uniform(2.5, 4.5)
        wallm = self.pick()
        thick = 0.2
        self.box(self.pick(), (0, 0, -0.05), (w + 2, d + 2, 0.1))
        for (x0, y0, x1, y1) in [(-w / 2, -d / 2, w / 2, -d / 2), (w / 2, -d / 2, w / 2, d / 2),
                                 (w / 2, d / 2, -w / 2, d / 2), (-w / 2, d / 2, -w / 2, -d / 2)]:
            length = math.hypot(x1 - x0, y1 - y0)
            ops = self.openings(length, h) if r.random() < 0.75 else []
            self.wall(r.choice([wallm, wallm, self.pick()]), x0, y0, x1, y1, h, thick, ops)
        if r.random() < 0.8 or corridor:
            self.box(self.pick(), (0, 0, h + 0.05), (w + 0.4, d + 0.4, 0.1))
            self.ceiling = h
        self.free = (-w / 2 + 0.5, -d / 2 + 0.5, w / 2 - 0.5, d / 2 - 0.5)
        self.extent = max(w, d)
        # beyond the windows: a ground plane and some far blocks, so windows show something
        self.box(self.pick(), (0, 0, -0.2), (80, 80, 0.2))
        for _ in range(r.randint(0, 4)):
            a = r.uniform(0, 2 * math.pi)
            dist = r.uniform(max(w, d), 30)
            bh = r.uniform(2, 15)
            self.box(self.pick(), (dist * math.cos(a), dist * math.sin(a), bh / 2),
                     (r.uniform(2, 8), r.uniform(2, 8), bh), r.uniform(0, math.pi))

    def layout_courtyard(self):
        r = self.rng
        w, d = r.uniform(8, 25), r.uniform(8, 25)
        h = r.uniform(3, 12)
        self.box(self.pick(), (0, 0, -0.05), (w + 40, d + 40, 0.1))
        wallm = self.pick()
        for (x0, y0, x1, y1) in [(-w / 2, -d / 2, w / 2, -d / 2), (w / 2, -d / 2, w / 2, d / 2),
                                 (w / 2, d / 2, -w / 2, d / 2), (-w / 2, d / 2, -w / 2, -d / 2)]:
            length = math.hypot(x1 - x0, y1 - y0)
            self.wall(wallm, x0, y0, x1, y1, h, 0.4, self.openings(length, min(h, 4)))
        if r.random() < 0.5:  # a colonnade with arches along one side
            colm, n = self.pick(), r.randint(3, 7)
            y = -d / 2 + r.uniform(1.5, 3)
            span = w / n
            ch = r.uniform(2.2, 4)
            for i in range(n + 1):
                x = -w / 2 + i * span
                self.add("cyl", colm, (x, y, ch / 2), (0.35, 0.35, ch))
                if i < n:
                    self.add("arch", colm, (x + span / 2, y, ch), (span / 2, 1.5, span / 2))
            self.blockers.append((0, y, 0.6, w))
        self.free = (-w / 2 + 1, -d / 2 + 1, w / 2 - 1, d / 2 - 1)
        self.extent = max(w, d)

    def layout_street(self):
        r = self.rng
        sw = r.uniform(5, 14)
        length = r.uniform(30, 60)
        self.box(self.pick(), (0, 0, -0.05), (sw + 40, length + 20, 0.1))
        self.box(self.pick(), (0, 0, 0.005), (sw * 0.6, length, 0.01))
        for side in (-1, 1):
            y = -length / 2
            while y < length / 2:
                bw = r.uniform(3, 10)
                bh = r.uniform(3, 20)
                bd = r.uniform(5, 10)
                m = self.pick()
                x = side * (sw / 2 + bd / 2)
                self.box(m, (x, y + bw / 2, bh / 2), (bd, bw - r.uniform(0, 0.5), bh))
                # windows as glass / emissive insets on the facade
                if r.random() < 0.7:
                    wm = r.choice([self.glass, self.pick()])
                    for z in range(1, int(bh // 3) + 1):
                        self.box(wm, (side * (sw / 2 - 0.03), y + bw / 2, z * 3 - 1.3),
                                 (0.08, bw * r.uniform(0.3, 0.8), r.uniform(0.6, 1.5)))
                y += bw
        self.free = (-sw / 2 + 0.8, -length / 2 + 3, sw / 2 - 0.8, length / 2 - 3)
        self.extent = length

    def layout_terrain(self):
        r = self.rng
        size = r.uniform(40, 120)
        # the grid is built at its real size (object scale 1): scene.ray_cast turns normals with
        # the object matrix, so a (size, size, 1) scale would make its normals near horizontal
        # and the camera check below would think every point was inside the ground
        v, f, _ = _grid_geom()
        me = bpy.data.meshes.new("terrain")
        me.from_pydata([(x * size, y * size, z) for (x, y, z) in v], [], f)
        me.polygons.foreach_set("use_smooth", [True] * len(me.polygons))
        me.materials.append(self.pick())
        g = bpy.data.objects.new("terrain", me)
        self.scene.collection.objects.link(g)
        tex = bpy.data.textures.new(f"terrain{self.scene_id}", r.choice(["CLOUDS", "VORONOI", "MUSGRAVE"]
                                                                    if hasattr(bpy.types, "MusgraveTexture")
                                                                    else ["CLOUDS", "VORONOI"]))
        if hasattr(tex, "noise_scale"):
            tex.noise_scale = r.uniform(0.3, 1.0)
        sub = g.modifiers.new("sub", "SUBSURF")
        sub.levels = sub.render_levels = 1
        disp = g.modifiers.new("disp", "DISPLACE")
        disp.texture = tex
        disp.texture_coords = "GLOBAL"
        disp.strength = r.uniform(0.2, 2.0)
        self.free = (-size / 4, -size / 4, size / 4, size / 4)
        self.extent = size / 2
        for _ in range(r.randint(2, 10)):  # boulders: displaced, subdivided spheres
            x, y = r.uniform(-size / 3, size / 3), r.uniform(-size / 3, size / 3)
            s = r.uniform(0.5, 4)
            b = self.add("sphere", self.pick(), (x, y, 0), (s, s * r.uniform(0.6, 1.4), s * r.uniform(0.4, 1)))
            self.displace(b, 0.3 * s)
            self.blockers.append((x, y, s * 0.8, 0))

    def displace(self, o, strength):
        sub = o.modifiers.new("sub", "SUBSURF")
        sub.levels = sub.render_levels = 2
        tex = bpy.data.textures.new(f"d{self.n}", self.rng.choice(["CLOUDS", "VORONOI"]))
        if hasattr(tex, "noise_scale"):
            tex.noise_scale = self.rng.uniform(0.2, 1.0)
        d = o.modifiers.new("disp", "DISPLACE")
        d.texture = tex
        d.strength = strength

    # -- props ---------------------------------------------------------------------------------
    def pick(self):
        """A material from the scene's palette: reused often, new ones now and then."""
        r = self.rng
        if not self.mats or (r.random() < 0.35 and len(self.mats) < 24):
            return self.material()
        return r.choice(self.mats)

    def props(self, points):
        """Geometry that stands on the free area, clear of the key points' camera columns."""
        r = self.rng
        x0, y0, x1, y1 = self.free
        area = (x1 - x0) * (y1 - y0)
        n = int(min(60, max(6, area / r.uniform(2, 8))))
        top = self.ceiling or 12.0
        kinds = ["box", "slab", "cyl", "sphere", "torus", "stairs", "column", "arch", "pole",
                 "railing", "clutter", "blob"]
        placed = 0
        for _ in range(n * 4):
            if placed >= n:
                break
            kind = r.choice(kinds)
            s = math.exp(r.uniform(math.log(0.15), math.log(2.5)))
            x, y = r.uniform(x0, x1), r.uniform(y0, y1)
            rad = s * 0.75
            if kind in ("stairs", "railing", "arch"):
                rad = s * 1.6
            near = min((math.hypot(x - px, y - py) for (px, py, _) in points), default=9)
            if near - rad < 0.35:
                continue
            self.prop(kind, x, y, s, min(top, 6.0))
            self.blockers.append((x, y, rad, 0))
            placed += 1

    def prop(self, kind, x, y, s, top):
        r = self.rng
        m = self.pick()
        rz = r.uniform(0, math.pi)
        if kind == "box":
            hgt = min(top - 0.1, s * r.uniform(0.5, 2))
            self.box(m, (x, y, hgt / 2), (s, s * r.uniform(0.4, 1.5), hgt), rz)
        elif kind == "slab":
            z = r.uniform(0.4, min(top - 0.2, 1.2))
            self.box(m, (x, y, z), (s * 1.5, s, 0.05), rz)
            for dx in (-1, 1):  # a table: slab on two legs
                self.box(m, (x + dx * 0.6 * s * math.cos(rz), y + dx * 0.6 * s * math.sin(rz), z / 2),
                         (0.05, 0.05, z), rz)
        elif kind == "cyl":
            hgt = min(top - 0.1, s * r.uniform(0.3, 3))
            self.add("cyl", m, (x, y, hgt / 2), (s, s, hgt))
        elif kind == "sphere":
            self.add("sphere", m, (x, y, s / 2 * r.uniform(1, 2)), (s, s, s))
        elif kind == "torus":
            self.add("torus", m, (x, y, s * 0.5), (s * 0.5, s * 0.5, s * 0.5), (r.uniform(0, 1.6), 0, rz))
        elif kind == "stairs":
            steps = r.randint(3, 10)
            sh = min(0.2, (top - 0.3) / steps)
            dx, dy = math.cos(rz), math.sin(rz)
            for k in range(steps):
                zz = sh * (k + 1)
                self.box(m, (x + dx * (k - steps / 2) * 0.3, y + dy * (k - steps / 2) * 0.3, zz / 2),
                         (0.3, s * 1.2, zz), rz)
        elif kind == "column":
            hgt = min(top, r.uniform(2, 5))
            self.add("cyl", m, (x, y, hgt / 2), (0.4 * s, 0.4 * s, hgt))
            self.box(m, (x, y, 0.1), (0.6 * s, 0.6 * s, 0.2))
            self.box(m, (x, y, hgt - 0.1), (0.6 * s, 0.6 * s, 0.2))
        elif kind == "arch":
            hgt = min(top - s, r.uniform(1.5, 3))
            dx, dy = math.cos(rz) * s, math.sin(rz) * s
            for sg in (-1, 1):
                self.add("cyl", m, (x + sg * dx, y + sg * dy, hgt / 2), (0.25, 0.25, hgt))
            self.add("arch", m, (x, y, hgt), (s, 1.5, s), (0, 0, rz))
        elif kind == "pole":
            hgt = min(top, r.uniform(1, 5))
            self.add("cyl", m, (x, y, hgt / 2), (0.05, 0.05, hgt))
        elif kind == "railing":
            dx, dy = math.cos(rz), math.sin(rz)
            n = r.randint(3, 8)
            for k in range(n):
                u = (k / (n - 1) - 0.5) * 2 * s
                self.add("cyl", m, (x + dx * u, y + dy * u, 0.5), (0.04, 0.04, 1.0))
            self.add("cyl", m, (x, y, 1.0), (0.06, 0.06, 2 * s), (math.pi / 2, 0, rz + math.pi / 2))
        elif kind == "clutter":  # many small things at a smaller scale
            for _ in range(r.randint(4, 12)):
                c = s * r.uniform(0.05, 0.25)
                self.add(r.choice(["box", "sphere", "cyl"]), self.pick(),
                         (x + r.uniform(-s, s) * 0.6, y + r.uniform(-s, s) * 0.6, c / 2), (c, c, c),
                         (0, 0, r.uniform(0, 3)))
        elif kind == "blob":
            b = self.add("sphere", m, (x, y, s / 2), (s, s, s))
            self.displace(b, 0.25 * s)

    # -- light ---------------------------------------------------------------------------------
    def lights(self, lighting):
        r = self.rng
        world = bpy.data.worlds.new("world")
        world.use_nodes = True
        self.scene.world = world
        nt = world.node_tree
        bg = nt.nodes.get("Background")
        if lighting in ("sun", "window"):
            sky = nt.nodes.new("ShaderNodeTexSky")
            sky.sky_type = "MULTIPLE_SCATTERING"
            elev = math.radians(r.uniform(4, 75))
            rot = r.uniform(0, 2 * math.pi)
            sky.sun_elevation, sky.sun_rotation = elev, rot
            sky.sun_disc = False  # the sun lamp below is the sun
            nt.links.new(sky.outputs["Color"], bg.inputs["Color"])
            bg.inputs["Strength"].default_value = r.uniform(0.04, 0.3)
            sun = bpy.data.lights.new("sun", "SUN")
            sun.energy = r.uniform(1, 6) * (1.0 if lighting == "sun" else 2.0)
            sun.angle = math.radians(r.uniform(0.5, 5))
            sun.color = blackbody(r.uniform(3500, 6500) if elev > 0.3 else r.uniform(2200, 3800))
            o = bpy.data.objects.new("sun", sun)
            d = Vector((math.cos(elev) * math.sin(rot), -math.cos(elev) * math.cos(rot), math.sin(elev)))
            o.rotation_euler = (-d).to_track_quat("-Z", "Y").to_euler()
            self.scene.collection.objects.link(o)
        elif lighting == "overcast":
            grey = r.uniform(0.6, 1.0)
            bg.inputs["Color"].default_value = (grey, grey * r.uniform(0.95, 1.0), grey * r.uniform(0.95, 1.1), 1)
            bg.inputs["Strength"].default_value = r.uniform(0.3, 2.0)
        else:  # night: a faint blue sky, the lamps below do the work
            bg.inputs["Color"].default_value = (0.02, 0.03, 0.06, 1)
            bg.inputs["Strength"].default_value = r.uniform(0.0, 0.5)
        x0, y0, x1, y1 = self.free
        n_lamps = {"sun": r.randint(0, 2), "overcast": r.randint(0, 2), "window": r.randint(0, 1),
                   "night": r.randint(2, 8)}[lighting]
        scale = max(1.0, (self.extent / 6.0) ** 2)
        for i in range(n_lamps):
            kind = r.choice(["POINT", "SPOT", "AREA"])
            li = bpy.data.lights.new(f"lamp{i}", kind)
            li.color = blackbody(r.uniform(1900, 8000))
            li.energy = r.uniform(30, 600) * scale
            if kind == "SPOT":
                li.spot_size = math.radians(r.uniform(30, 120))
                li.spot_blend = r.uniform(0, 1)
            if kind == "AREA":
                li.size = r.uniform(0.2, 2.0)
            if hasattr(li, "shadow_soft_size"):
                li.shadow_soft_size = r.uniform(0.02, 0.5)
            o = bpy.data.objects.new(f"lamp{i}", li)
            zmax = (self.ceiling - 0.15) if self.ceiling else r.uniform(2, 8)
            o.location = (r.uniform(x0, x1), r.uniform(y0, y1), r.uniform(min(1.5, zmax), zmax))
            o.rotation_euler = (r.uniform(-0.6, 0.6), r.uniform(-0.6, 0.6), r.uniform(0, 6.3))
            self.scene.collection.objects.link(o)
            if r.random() < 0.5:  # a visible glowing fixture at the lamp
                self.add("sphere", self.material("emission"), tuple(o.location) if kind != "AREA" else
                         (o.location.x, o.location.y, o.location.z + 0.05), (0.15, 0.15, 0.15))
        for _ in range(r.randint(0, 3) if lighting != "night" else r.randint(1, 4)):
            # emissive panels on walls / the ceiling
            z = (self.ceiling - 0.06) if self.ceiling and r.random() < 0.5 else r.uniform(0.5, 3)
            self.box(self.material("emission"), (r.uniform(x0, x1), r.uniform(y0, y1), z),
                     (r.uniform(0.3, 1.5), r.uniform(0.3, 1.5), 0.04), r.uniform(0, 3))

    # -- the scene -----------------------------------------------------------------------------
    def build(self, scene, n_points, heights, min_height=0.3, max_height=3.1):
        """Build the scene into ``scene`` and return ``(points, info)``: ``n_points`` key points
        ``(x, y, ground_z, [heights])`` whose camera positions at every height are free of
        geometry (checked by ray casts), and a dict describing the draw."""
        self.scene = scene
        r = self.rng
        layout = r.choices(LAYOUTS, [30, 15, 20, 20, 15])[0]
        lighting = r.choice(LIGHTINGS)
        if layout in ("courtyard", "street", "terrain") and lighting == "window":
            lighting = "sun"
        self.glass = self.material("glass")
        if layout in ("room", "corridor"):
            self.layout_room(corridor=layout == "corridor")
        else:
            getattr(self, f"layout_{layout}")()
        # candidate points first, props around them, then check with rays
        x0, y0, x1, y1 = self.free
        # (the same scene for any n_points <= 2: the draws do not depend on it up to there)
        keep = max(4, 2 * n_points)
        cands = [(r.uniform(x0, x1), r.uniform(y0, y1), 0.0) for _ in range(2 * keep)]
        cands = [c for c in cands if all(math.hypot(c[0] - bx, c[1] - by) > br + 0.4
                                         for (bx, by, br, _) in self.blockers)]
        self.props(cands[:keep])
        self.lights(lighting)
        hmax = max_height if self.ceiling is None else min(max_height, self.ceiling - 0.3)
        hmin = min(min_height, hmax)
        hs = ([hmin] if heights == 1 else
              [hmin + i * (hmax - hmin) / (heights - 1) for i in range(heights)])
        # near-field objects: something within arm's reach of some cameras
        for (px, py, _) in cands[:keep]:
            if r.random() < 0.3:
                a, dist = r.uniform(0, 2 * math.pi), r.uniform(0.6, 1.2)
                s = r.uniform(0.1, 0.35)
                self.add(r.choice(["sphere", "box", "cyl", "torus"]), self.pick(),
                         (px + dist * math.cos(a), py + dist * math.sin(a), r.uniform(0.2, max(0.3, hmax))),
                         (s, s, s), (r.uniform(0, 3), r.uniform(0, 3), 0))
        bpy.context.view_layer.update()
        deps = bpy.context.evaluated_depsgraph_get()
        points = []
        for (px, py, _) in cands:
            if len(points) == n_points:
                break
            ground = self.ground(deps, px, py)
            if ground is None:
                continue
            if all(self.clear(deps, Vector((px, py, ground + h))) for h in hs):
                points.append((px, py, ground, hs))
        info = dict(layout=layout, lighting=lighting, materials=len(self.mats),
                    objects=len(scene.collection.objects), ceiling=self.ceiling)
        return points, info

    def ground(self, deps, x, y):
        top = (self.ceiling - 0.01) if self.ceiling else 100.0
        hit, loc, *_ = self.scene.ray_cast(deps, Vector((x, y, top)), Vector((0, 0, -1)))
        return loc.z if hit else None

    def clear(self, deps, p, radius=0.25):
        """True if p is outside every object and nothing is within `radius`: a ray in each of
        14 directions must not hit closer than radius, nor hit a back face (p inside a mesh)."""
        dirs = [Vector(d) for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1))]
        dirs += [Vector((a, b, c)).normalized() for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)]
        for d in dirs:
            hit, loc, nrm, *_ = self.scene.ray_cast(deps, p, d)
            if not hit:
                continue
            if (loc - p).length < radius or nrm.dot(d) > 0:
                return False
        return True

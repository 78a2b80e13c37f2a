"""Surround-view renderer of a parking scene (docs/design.md §1, §8): numpy + OpenCV, no loop over pixels.

How a frame is made, per camera (front, left, right, rear):

1. Rays. Pixel (u, v) (integer coordinates are pixel centres, as in OpenCV) looks along
   K⁻¹·[u, v, 1] in the optical frame; the inverse of the ego→optical permutation and the
   camera's extrinsics turn that into a direction in the ego frame. These are computed once.
2. Planes. The ego stands on the ground (z = 0, no roll or pitch), so where a ray meets the
   ground plane — and the ceiling plane of a garage — is fixed *in the ego frame*; only a planar
   rotation and translation moves it into the world. Each pixel therefore keeps its ego-frame hit
   point, and a frame is one affine transform (`cv2.transform`) plus one texture lookup
   (`cv2.remap`) per plane. The texture is a raster of the world (markings, stains, shadows and
   light baked in) at `texture_res` m/texel with a mip pyramid; each pixel samples the level
   matching its footprint on the ground (fixed too), so far lines do not shimmer. Pixels are
   grouped by (plane, level) in a packed buffer, then put back in place by a nearest remap.
   Pixels above the horizon outdoors see a fixed sky gradient.
3. Boxes. Every box (parked cars' bodies, cabins and wheels, pillars, walls, buildings) has its
   corners moved into the optical frame; each face turned towards the camera is clipped to the
   near plane when it straddles it, projected and filled (`cv2.fillConvexPoly`) with its flat
   shade (ambient + a main and a fill light, Lambert). Occlusion is by drawing order, and the
   order is exact, not a distance heuristic: objects (a car's boxes form one object) have
   disjoint footprints (scene.py guarantees it), so any two that overlap in the view have a
   vertical separating plane, precomputed from their footprints, and the one on the camera's
   side is in front; a topological sort of that relation (acyclic for disjoint convex objects
   in the plane) gives a far-to-near order. Inside a car the boxes are stacked (wheels under
   the body under the cabin) and drawn from the farthest from the camera's height to the
   nearest. Boxes always hide the ground and ceiling behind them (a ray meets a box before it
   could cross either plane), so painting them over the textured planes is exact too.

`Renderer(scene, camera_config).render((x, y, yaw))` returns (4, H, W, 3) uint8 RGB, and
`.depth((x, y, yaw))` the (4, H, W) depth of what each of those pixels shows: the faces are
filled as in `render`, in the same order, with their index instead of their colour, and each
pixel's depth is where its ray meets the plane of the face it shows (or the ground or
ceiling plane; 0 for the sky). Depth is the distance along the camera's optical axis, the d of
the lift-splat's frustum.
"""

from __future__ import annotations

import json
import math
from collections import OrderedDict

import cv2
import numpy as np

from jparking import geometry
from jparking.sim.scene import Box, Scene

ROW = 512  # width of the packed per-(plane, level) pixel buffer
NEAR = 0.05  # near plane (m along the optical axis)
MAX_RANGE = 150.0  # ground/ceiling hits farther than this (m) are clamped
CULL_RANGE = 60.0  # boxes farther than this from the ego are not drawn (buildings excepted)

# Box faces as corner indices (corners 0-3 bottom counter-clockwise, 4-7 top): bottom, top, sides.
FACES = np.array([[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])
FACES_L = FACES.tolist()
EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])


class Renderer:
    """Renders the four cameras of `camera_config` (geometry.load_camera_config format, None:
    the reference rig) at `render_size` (width, height) from any ego pose in `scene`."""

    def __init__(self, scene: Scene, camera_config: dict | None = None, render_size=(480, 270),
                 texture_res: float = 0.025, levels: int = 5):
        self.scene = scene
        self.cam_cfg = camera_config or geometry.REFERENCE_CAMERA_CONFIG
        self.W, self.H = int(render_size[0]), int(render_size[1])
        ks, _, c2v = geometry.camera_matrices(self.cam_cfg, image_size=(self.H, self.W))
        self.K, self.cam2veh = ks, c2v
        self.texture_res = float(texture_res)
        self.levels = int(levels)
        # textures (world rasters, lighting baked in) and their pyramids
        self.ground_tex, planes, self.far_color = scene_textures(scene, self.texture_res, self.levels)
        self.planes = list(planes)

        # boxes: corners, face normals and shaded face colours (static)
        self.boxes = list(scene.obstacles)
        self._box_arrays()

        # per camera: rays, plane hits, pixel groups
        self.cams = [self._setup_camera(i) for i in range(4)]

    # ------------------------------------------------------------------------------------------
    def _setup_camera(self, i: int) -> dict:
        H, W = self.H, self.W
        k_inv = np.linalg.inv(self.K[i])
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        q = np.stack([u, v, np.ones_like(u)], -1)  # (H, W, 3)
        d_opt = q @ k_inv.T
        d_cam = d_opt @ geometry.EGO_TO_OPTICAL[:3, :3]  # optical -> camera's ego-convention frame (P^T = P^-1)
        d_ego = d_cam @ self.cam2veh[i][:3, :3].T  # (H, W, 3) in the ego frame
        o_ego = self.cam2veh[i][:3, 3]
        dz = d_ego[..., 2]
        group_of = np.full((H, W), -1, np.int64)  # -1: static (sky)
        groups = []  # (plane index, level, flat pixel indices, ego hit xy)
        for p, (name, z, pyr, res) in enumerate(self.planes):
            if name == "ground":
                sel = dz < -1e-6
            else:
                sel = dz > 1e-6
            if not sel.any():
                continue
            t = np.where(sel, (z - o_ego[2]) / np.where(sel, dz, 1.0), 0.0)
            hit = o_ego[:2] + t[..., None] * d_ego[..., :2]  # (H, W, 2) ego frame
            rel = hit - o_ego[:2]
            dist = np.linalg.norm(rel, axis=-1)
            scale = np.minimum(1.0, MAX_RANGE / np.maximum(dist, 1e-9))
            hit = o_ego[:2] + rel * scale[..., None]
            # ground footprint of a pixel -> mip level (fixed in the ego frame)
            gu = np.linalg.norm(np.gradient(hit, axis=1), axis=-1)
            gv = np.linalg.norm(np.gradient(hit, axis=0), axis=-1)
            foot = np.maximum(gu, gv)
            lvl = np.clip(np.floor(np.log2(np.maximum(foot, 1e-9) / res) + 0.5), 0, len(pyr) - 1).astype(int)
            lvl[scale < 1.0] = len(pyr) - 1
            for lv in range(len(pyr)):
                m = sel & (lvl == lv)
                if m.any():
                    group_of[m] = len(groups)
                    idx = np.flatnonzero(m)
                    groups.append((p, lv, idx, hit.reshape(-1, 2)[idx].astype(np.float32)))
        # depth along the optical axis of each pixel's nearest plane hit (d_opt has z = 1, so the
        # ray parameter t is that depth); 0 where the ray meets neither plane
        plane_depth = np.full((H, W), np.inf)
        for name, z, _, _ in self.planes:
            sel = dz < -1e-6 if name == "ground" else dz > 1e-6
            t = (z - o_ego[2]) / np.where(sel, dz, 1.0)
            plane_depth = np.where(sel & (t > 0), np.minimum(plane_depth, t), plane_depth)
        plane_depth[~np.isfinite(plane_depth)] = 0.0
        static = np.flatnonzero(group_of.ravel() < 0)
        # packed buffer layout: each group padded to whole rows of ROW pixels
        rows = 0
        pos = np.zeros(H * W, np.int64)
        entries = []
        for p, lv, idx, hit in groups:
            n = idx.size
            nrows = -(-n // ROW)
            pos[idx] = rows * ROW + np.arange(n)
            coords = np.zeros((nrows * ROW, 2), np.float32)
            coords[:] = -1000.0  # padding samples land outside the texture
            coords[:n] = hit
            entries.append((p, lv, rows, rows + nrows, coords.reshape(nrows, ROW, 2)))
            rows += nrows
        nstatic_rows = -(-max(static.size, 1) // ROW)
        pos[static] = rows * ROW + np.arange(static.size)
        buf = np.zeros((rows + nstatic_rows, ROW, 3), np.uint8)
        if static.size:
            buf.reshape(-1, 3)[rows * ROW: rows * ROW + static.size] = self._sky(d_ego.reshape(-1, 3)[static])
        unpack = np.stack([pos % ROW, pos // ROW], -1).reshape(H, W, 2).astype(np.int16)
        axis = self.cam2veh[i][:3, :3] @ geometry.EGO_TO_OPTICAL[:3, :3].T @ (0.0, 0.0, 1.0)  # optical axis, ego
        return {"entries": entries, "buf": buf, "unpack": unpack, "rays": d_ego.reshape(-1, 3), "axis": axis,
                "plane_depth": plane_depth.astype(np.float32)}

    def _sky(self, dirs: np.ndarray) -> np.ndarray:
        """Colours of rays that meet neither plane: a sky gradient outdoors, dark indoors."""
        s = self.scene
        light = np.asarray(s.light_color) * s.light_level
        if s.kind == "underground":
            col = np.asarray(s.sky_color) * 0.3 * light
            return np.tile(np.clip(col * 255, 0, 255).astype(np.uint8), (dirs.shape[0], 1))
        elev = np.arcsin(np.clip(dirs[:, 2] / np.linalg.norm(dirs, axis=1), -1, 1))
        f = np.clip(elev / 0.8, 0, 1)[:, None] ** 0.6
        horizon = np.array([0.85, 0.87, 0.88])
        col = (horizon * (1 - f) + np.asarray(s.sky_color) * f) * np.clip(light, 0, 1.3)
        return np.clip(col * 255, 0, 255).astype(np.uint8)

    def _box_arrays(self):
        boxes = self.boxes
        n = len(boxes)
        verts = np.stack([b.vertices for b in boxes]) if n else np.zeros((0, 8, 3))
        self.box_verts = verts  # (n, 8, 3) world
        ctr = verts.mean(1)
        fc = verts[:, FACES].mean(2)  # (n, 6, 3) face centres
        a = verts[:, FACES[:, 1]] - verts[:, FACES[:, 0]]
        b = verts[:, FACES[:, 3]] - verts[:, FACES[:, 0]]
        nrm = np.cross(a, b)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=-1, keepdims=True), 1e-12)
        flip = np.einsum("nfd,nfd->nf", nrm, fc - ctr[:, None]) < 0  # make them point outwards
        nrm[flip] *= -1
        self.face_centres, self.face_normals = fc, nrm
        self.box_zrange = np.stack([verts[:, 0, 2], verts[:, 4, 2]], -1) if n else np.zeros((0, 2))
        self.face_colors = self._shade(boxes, nrm)
        self.face_color_lists = [[tuple(int(c) for c in col) for col in box] for box in self.face_colors]
        self.face_id_lists = [[6 * j + f + 1 for f in range(6)] for j in range(n)]  # depth(): 0 is no face

        # objects: a group's boxes, or a box alone; their footprints are disjoint (scene.py)
        groups: dict[int, list[int]] = {}
        objects: list[list[int]] = []
        for j, bx in enumerate(self.boxes):
            if bx.group >= 0:
                if bx.group not in groups:
                    groups[bx.group] = []
                    objects.append(groups[bx.group])
                groups[bx.group].append(j)
            else:
                objects.append([j])
        self.objects = objects
        m = len(objects)
        main = [max(o, key=lambda j: self.boxes[j].length * self.boxes[j].width) for o in objects]
        foot = np.stack([self.boxes[j].corners for j in main]) if m else np.zeros((0, 4, 2))
        self.obj_foot = foot  # (m, 4, 2) footprint of each object
        self.obj_xy = foot.mean(1) if m else np.zeros((0, 2))
        self.obj_radius = np.linalg.norm(foot - self.obj_xy[:, None], axis=-1).max(1) if m else np.zeros(0)
        self.obj_far = np.array([self.boxes[o[0]].kind == "building" for o in objects], bool)
        self.obj_of_box = np.zeros(n, np.int64)
        for i, o in enumerate(objects):
            self.obj_of_box[o] = i
        self.sep = _separating_lines(foot)  # (m, m, 3)
        # a stack (a car) is drawn box by box from the farthest from each camera's height
        # to the nearest (cameras stay at their height: the ego never rolls or pitches)
        self.stack_order = []
        for i in range(4):
            zc = self.cam2veh[i][2, 3]
            orders = []
            for o in objects:
                zr = self.box_zrange[o]
                gap = np.maximum(zr[:, 0] - zc, zc - zr[:, 1]).clip(0)
                orders.append([o[t] for t in np.argsort(-gap, kind="stable")])
            self.stack_order.append(orders)

    def _shade(self, boxes, nrm) -> np.ndarray:
        """(n, 6, 3) uint8 flat colour per face: ambient + a main and a fill light, Lambert."""
        s = self.scene
        sun = np.asarray(s.sun_dir, np.float64)
        sun /= np.linalg.norm(sun)
        fill = np.array([-sun[0] + 0.4, -sun[1] + 0.3, 0.6])
        fill /= np.linalg.norm(fill)
        light = np.asarray(s.light_color) * s.light_level
        out = np.zeros((len(boxes), 6, 3), np.uint8)
        for j, b in enumerate(boxes):
            lam = s.ambient + (1 - s.ambient) * (0.75 * np.clip(nrm[j] @ sun, 0, 1) + 0.35 * np.clip(nrm[j] @ fill, 0, 1))
            col = np.asarray(b.color)[None] * lam[:, None] * light[None]
            if b.kind == "car_cabin":  # glass: a touch of reflected light
                col = col + 0.06 * light[None]
            out[j] = np.clip(col * 255, 0, 255).astype(np.uint8)
        return out

    # ------------------------------------------------------------------------------------------
    def render(self, ego_xyyaw) -> np.ndarray:
        """(4, H, W, 3) uint8 RGB images of the cameras front, left, right, rear with the ego's
        rear axle at world (x, y) heading yaw (radians), on the ground."""
        x, y, yaw = (float(v) for v in ego_xyyaw)
        out = np.empty((4, self.H, self.W, 3), np.uint8)
        ego = geometry.pose_to_matrix(x, y, 0.0, 0.0, yaw, 0.0)
        c, s = math.cos(yaw), math.sin(yaw)
        x0, _, y0, _ = self.scene.bounds
        box_sel, pos = self._near_boxes(x, y)
        for i, cam in enumerate(self.cams):
            buf = cam["buf"]
            for p, lv, r0, r1, coords in cam["entries"]:
                _, _, pyr, res = self.planes[p]
                rl = res * (2 ** lv)
                m = np.array([[c, -s, x - x0], [s, c, y - y0]], np.float64) / rl
                m1, m2 = cv2.convertMaps(cv2.transform(coords, m), None, cv2.CV_16SC2)
                cv2.remap(pyr[lv], m1, m2, cv2.INTER_LINEAR, dst=buf[r0:r1],
                          borderMode=cv2.BORDER_CONSTANT, borderValue=self.far_color)
            img = cv2.remap(buf, cam["unpack"], None, cv2.INTER_NEAREST)
            if box_sel.size:
                self._draw_boxes(i, ego, box_sel, pos, img, self.face_color_lists)
            out[i] = img
        return out

    def _near_boxes(self, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
        """The boxes of objects near enough to (x, y) to be drawn (buildings always), and the map
        from a box to its row among them (-1: not drawn)."""
        d = np.linalg.norm(self.obj_xy - (x, y), axis=1) - self.obj_radius
        near = (d < CULL_RANGE) | self.obj_far
        box_sel = np.flatnonzero(near[self.obj_of_box]) if self.obj_of_box.size else np.zeros(0, np.int64)
        pos = np.full(self.obj_of_box.size, -1, np.int64)
        pos[box_sel] = np.arange(box_sel.size)
        return box_sel, pos

    def depth(self, ego_xyyaw) -> np.ndarray:
        """(4, H, W) float32 depth (m along each camera's optical axis) of the surface each pixel of
        `render(ego_xyyaw)` shows; 0 where it shows the sky."""
        x, y, yaw = (float(v) for v in ego_xyyaw)
        out = np.empty((4, self.H, self.W), np.float32)
        ego = geometry.pose_to_matrix(x, y, 0.0, 0.0, yaw, 0.0)
        box_sel, pos = self._near_boxes(x, y)
        for i, cam in enumerate(self.cams):
            depth = cam["plane_depth"].copy()
            if box_sel.size:
                ids = np.zeros((self.H, self.W), np.int32)
                self._draw_boxes(i, ego, box_sel, pos, ids, self.face_id_lists)
                hit = np.flatnonzero(ids.ravel())
                if hit.size:
                    # per drawn face: its normal in the ego frame and its plane's offset from
                    # the camera; per drawn box: its depth range along the optical axis
                    o_w = (ego @ self.cam2veh[i])[:3, 3]
                    nrm = self.face_normals[box_sel] @ ego[:3, :3]  # (n, 6, 3) world -> ego
                    reach = np.einsum("nfd,nfd->nf", self.face_normals[box_sel], self.face_centres[box_sel] - o_w)
                    zs = (self.box_verts[box_sel] - o_w) @ (ego[:3, :3] @ cam["axis"])  # (n, 8)
                    face_id = ids.ravel()[hit] - 1
                    row, face = pos[face_id // 6], face_id % 6
                    along = np.einsum("pd,pd->p", nrm[row, face], cam["rays"][hit])  # ego rays, optical z = 1
                    t = reach[row, face] / np.where(np.abs(along) > 1e-9, along, 1e-9)
                    # a pixel on a face's outline may look just past it: keep t within the
                    # box's own depth range, and never behind the ground its ray meets
                    t = np.clip(t, np.maximum(zs.min(1), NEAR)[row], zs.max(1)[row])
                    behind = depth.ravel()[hit]
                    depth.ravel()[hit] = np.where(behind > 0, np.minimum(t, behind), t)
            out[i] = depth
        return out

    def _draw_boxes(self, i: int, ego: np.ndarray, box_sel: np.ndarray, pos: np.ndarray, img: np.ndarray,
                    colors: list):
        """Paint boxes `box_sel` into camera i's image, farthest object first, in an order that
        is exact for objects with disjoint footprints, each face with its value in `colors`
        (per box, per face); `pos` maps a box to its row in box_sel."""
        cam_w = ego @ self.cam2veh[i]
        w2o = geometry.EGO_TO_OPTICAL @ np.linalg.inv(cam_w)  # world -> optical
        rot, tr = w2o[:3, :3], w2o[:3, 3]
        cam_xyz = cam_w[:3, 3]
        v_o = self.box_verts[box_sel] @ rot.T + tr  # (n, 8, 3) optical
        front = np.einsum("nfd,nfd->nf", cam_xyz - self.face_centres[box_sel], self.face_normals[box_sel]) > 1e-9
        k = self.K[i]
        fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
        H, W = self.H, self.W
        z = v_o[..., 2]
        zmin, zmax = z.min(1), z.max(1)
        uv = v_o[..., :2] / np.maximum(z, NEAR)[..., None] * (fx, fy) + (cx, cy)
        lo, hi = uv.min(1), uv.max(1)
        straddle = zmin < NEAR
        vis = (zmax >= NEAR) & front.any(1) & (straddle | ((hi[:, 0] >= 0) & (lo[:, 0] <= W - 1) &
                                                           (hi[:, 1] >= 0) & (lo[:, 1] <= H - 1)))
        if not vis.any():
            return
        uvi = np.round(uv * 8).astype(np.int32)  # 3 bits of sub-pixel precision

        # depth order of the visible objects; inside a car, its stacking order for this camera
        vis_obj = np.unique(self.obj_of_box[box_sel[vis]])
        order = _depth_order(self.obj_foot[vis_obj], self.sep[np.ix_(vis_obj, vis_obj)], cam_xyz[:2])
        stacks = self.stack_order[i]
        front_l = front.tolist()
        vis_l = vis.tolist()
        straddle_l = straddle.tolist()
        pos_l = pos
        for o in vis_obj[order].tolist():
            for b in stacks[o]:
                j = int(pos_l[b])
                if not vis_l[j]:
                    continue
                cols = colors[b]
                clip = straddle_l[j]
                if clip:
                    vj = v_o[j].tolist()
                fj = front_l[j]
                for f in range(6):
                    if not fj[f]:
                        continue
                    q = FACES_L[f]
                    if clip and min(vj[t][2] for t in q) < NEAR:
                        pts = _clip_polygon_near([vj[t] for t in q])
                        if len(pts) < 3:
                            continue
                        pix = np.array([(round((px / pz * fx + cx) * 8), round((py / pz * fy + cy) * 8))
                                        for px, py, pz in pts], np.int32)
                    else:
                        pix = uvi[j, q]
                    cv2.fillConvexPoly(img, pix, cols[f], cv2.LINE_8, 3)

    # ------------------------------------------------------------------------------------------
    def mark_ground(self, xy, radius: float, rgb=(255, 0, 255)):
        """Paint a disc of `radius` m at world `xy` into the ground texture (tests, debugging)."""
        x0, _, y0, _ = self.scene.bounds
        c = ((xy[0] - x0) / self.texture_res, (xy[1] - y0) / self.texture_res)
        tex = self.ground_tex.copy()
        cv2.circle(tex, (int(round(c[0] * 16)), int(round(c[1] * 16))), int(round(radius / self.texture_res * 16)),
                   tuple(int(v) for v in rgb), -1, cv2.LINE_AA, shift=4)
        self.ground_tex = tex
        self.planes[0] = ("ground", 0.0, _pyramid(tex, self.levels), self.texture_res)


def _clip_polygon_near(poly: list) -> list:
    """Clip a convex polygon [(x, y, z), ...] in optical coordinates to z >= NEAR
    (Sutherland–Hodgman against one plane, on plain floats: it runs per face)."""
    out = []
    k = len(poly)
    for t in range(k):
        a, b = poly[t], poly[(t + 1) % k]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            f = (NEAR - a[2]) / (b[2] - a[2])
            out.append((a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), NEAR))
    return out


def _separating_lines(foot: np.ndarray) -> np.ndarray:
    """(m, m, 3) lines (a, b, c) with a·x + b·y + c > 0 on object i's side of a line that
    separates footprints i and j (all zeros where they overlap or i == j)."""
    m = foot.shape[0]
    out = np.zeros((m, m, 3))
    if m < 2:
        return out
    best = np.full((m, m), 0.0)  # width of the widest gap found
    for poly in ("i", "j"):
        src = foot
        for e in range(2):
            edge = src[:, e + 1] - src[:, e]
            axis = np.stack([-edge[:, 1], edge[:, 0]], -1)
            axis /= np.linalg.norm(axis, axis=1, keepdims=True)
            ax = axis[:, None, :] if poly == "i" else axis[None, :, :]
            ax = np.broadcast_to(ax, (m, m, 2))
            pi = np.einsum("ijd,icd->ijc", ax, foot)  # (m, m, 4) projections of i's corners
            pj = np.einsum("ijd,jcd->ijc", ax, foot)
            gap_hi = pj.min(-1) - pi.max(-1)  # i below j along the axis
            gap_lo = pi.min(-1) - pj.max(-1)  # i above j
            for gap, sgn, mid in ((gap_hi, -1.0, 0.5 * (pj.min(-1) + pi.max(-1))),
                                  (gap_lo, 1.0, 0.5 * (pi.min(-1) + pj.max(-1)))):
                better = gap > best
                best = np.where(better, gap, best)
                line = np.concatenate([sgn * ax, (-sgn * mid)[..., None]], -1)
                out = np.where(better[..., None], line, out)
    return out


def _depth_order(foot: np.ndarray, sep: np.ndarray, cam_xy: np.ndarray) -> np.ndarray:
    """Drawing order (farthest first) of objects with disjoint footprints (m, 4, 2) seen from
    cam_xy: a topological sort of "i hides j", which holds when their directions from the camera
    overlap and the camera is on i's side of their separating line (in the plane, such a
    relation between disjoint convex objects has no cycles)."""
    m = foot.shape[0]
    if m < 2:
        return np.arange(m)
    rel = foot - cam_xy
    ang = np.arctan2(rel[..., 1], rel[..., 0])  # (m, 4)
    ref = np.arctan2(*(rel.mean(1)[:, ::-1].T))  # direction of each object's centre
    da = (ang - ref[:, None] + np.pi) % (2 * np.pi) - np.pi
    lo, hi = ref + da.min(1), ref + da.max(1)
    wide = (hi - lo) > np.pi - 1e-3  # the camera is almost inside: overlaps everything
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    dmid = np.abs((mid[:, None] - mid[None, :] + np.pi) % (2 * np.pi) - np.pi)
    overlap = (dmid < half[:, None] + half[None, :]) | wide[:, None] | wide[None, :]
    side = sep[..., 0] * cam_xy[0] + sep[..., 1] * cam_xy[1] + sep[..., 2]
    hides = overlap & (side > 0) & np.any(sep != 0, -1)  # hides[i, j]: i in front of j
    dist = np.linalg.norm(rel.mean(1), axis=1)
    # Kahn's algorithm by layers: an object is drawn once everything it hides is drawn; within a
    # layer, farthest first. A cycle (only possible for touching objects) falls back to distance.
    waits = hides.sum(1)
    done = np.zeros(m, bool)
    order = []
    while len(order) < m:
        ready = np.flatnonzero(~done & (waits == 0))
        if ready.size == 0:
            rest = np.flatnonzero(~done)
            ready = rest[[np.argmax(dist[rest])]]
        ready = ready[np.argsort(-dist[ready], kind="stable")]
        order.extend(ready.tolist())
        done[ready] = True
        waits = waits - hides[:, ready].sum(1)
    return np.asarray(order, np.int64)


# The textures of the last few lots: an evaluation renders each lot twice, sighted and with its
# cameras ablated (another rig, the same world), one right after the other. 0: none kept.
_TEXTURES: OrderedDict = OrderedDict()
TEXTURE_CACHE = 16


def scene_textures(scene: Scene, texture_res: float, levels: int):
    """(ground texture, [(plane, height, pyramid, texels m)], far colour) of `scene`: a function
    of the lot alone (its texture seed and layout), made once for the last `TEXTURE_CACHE`
    lots of this process and shared, read-only, by their renderers."""
    key = (json.dumps(scene.to_dict(), sort_keys=True), float(texture_res), int(levels))
    if key in _TEXTURES:
        _TEXTURES.move_to_end(key)
        return _TEXTURES[key]
    rng = np.random.default_rng(scene.texture_seed)
    ground = ground_texture(scene, texture_res, rng)
    planes = [("ground", 0.0, _pyramid(ground, levels), texture_res)]
    if scene.kind == "underground":
        ceil_res = 0.05
        planes.append(("ceiling", scene.ceiling_height, _pyramid(ceiling_texture(scene, ceil_res, rng), 3), ceil_res))
    for _, _, pyr, _ in planes:
        for level in pyr:
            level.flags.writeable = False
    made = (ground, tuple(planes), tuple(float(v) for v in ground[:8, :8].reshape(-1, 3).mean(0)))
    _TEXTURES[key] = made
    while len(_TEXTURES) > TEXTURE_CACHE:
        _TEXTURES.popitem(last=False)
    return made


def _pyramid(tex: np.ndarray, levels: int) -> list[np.ndarray]:
    pyr = [tex]
    for _ in range(levels - 1):
        if min(pyr[-1].shape[:2]) < 8:
            break
        pyr.append(cv2.pyrDown(pyr[-1]))
    return pyr


# ----------------------------------------------------------------------------------------------
# Textures
# ----------------------------------------------------------------------------------------------


def _noise(rng, shape, cell: int) -> np.ndarray:
    """Smooth noise in about [-1, 1] with features of `cell` texels."""
    h, w = shape
    small = rng.standard_normal((max(2, h // cell + 2), max(2, w // cell + 2))).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur; wide ones are done on a downsampled copy (the result is smooth anyway)."""
    f = int(max(1, sigma // 3))
    if f == 1:
        return cv2.GaussianBlur(img, (0, 0), sigma)
    h, w = img.shape[:2]
    small = cv2.resize(img, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
    return cv2.resize(cv2.GaussianBlur(small, (0, 0), sigma / f), (w, h), interpolation=cv2.INTER_LINEAR)


def _to_px(scene: Scene, res: float, xy) -> np.ndarray:
    x0, _, y0, _ = scene.bounds
    xy = np.asarray(xy, np.float64)
    return (xy - (x0, y0)) / res


def ground_texture(scene: Scene, res: float, rng: np.random.Generator) -> np.ndarray:
    """(Ht, Wt, 3) uint8 RGB raster of the ground over `scene.bounds`, texel (i, j) at world
    (xmin + i·res, ymin + j·res): asphalt/concrete, stains, markings, shadows, light."""
    s = scene
    x0, x1, y0, y1 = s.bounds
    w, h = int(math.ceil((x1 - x0) / res)) + 1, int(math.ceil((y1 - y0) / res)) + 1
    base = np.asarray(s.ground_color, np.float32)
    tex = np.empty((h, w, 3), np.float32)
    tex[:] = base
    rough = s.ground_roughness
    shade = 1.0 + rough * (1.2 * _noise(rng, (h, w), int(4.0 / res)) + 0.8 * _noise(rng, (h, w), int(0.6 / res)))
    shade += rough * 0.5 * rng.standard_normal((h, w)).astype(np.float32) * 0.3
    tex *= shade[..., None]
    px = lambda xy: _to_px(s, res, xy)  # noqa: E731
    S = 16  # subpixel shift for cv2 drawing (4 bits)

    def poly(img, corners, value):
        cv2.fillPoly(img, [np.round(px(corners) * S).astype(np.int32)], value, cv2.LINE_AA, shift=4)

    # outside the slot rows (ground lots): kerb and pavement/grass bands
    if s.kind == "ground":
        outer = np.zeros((h, w), np.float32)
        ymin_rows = min(sl.corners[:, 1].min() for sl in s.slots)  # a leaning row reaches deeper
        ymax_rows = max(sl.corners[:, 1].max() for sl in s.slots)
        band = 0.6
        for yb, sgn in ((ymax_rows + band, 1), (ymin_rows - band, -1)):
            far = yb + sgn * 100
            poly(outer, np.array([[x0 - 1, yb], [x1 + 1, yb], [x1 + 1, far], [x0 - 1, far]]), 1.0)
        grass = np.array([0.30, 0.38, 0.22], np.float32) if rng.random() < 0.5 else np.array([0.5, 0.48, 0.45], np.float32)
        gtex = grass * (1 + 0.15 * _noise(rng, (h, w), int(1.0 / res)))[..., None]
        tex = tex * (1 - outer[..., None]) + gtex * outer[..., None]
        kerb = np.zeros((h, w), np.float32)
        for yb in (ymax_rows + band, ymin_rows - band):
            poly(kerb, np.array([[x0 - 1, yb - 0.12], [x1 + 1, yb - 0.12], [x1 + 1, yb + 0.12], [x0 - 1, yb + 0.12]]), 1.0)
        tex = tex * (1 - kerb[..., None]) + np.float32(0.7) * kerb[..., None]

    # stains and patches
    n_st = int(s.stains * 0.04 * len(s.slots) * 6)
    stain = np.zeros((h, w), np.float32)
    for _ in range(n_st):
        sl = s.slots[int(rng.integers(len(s.slots)))]
        c = np.asarray(sl.center) + rng.normal(0, [sl.width * 0.2, sl.depth * 0.2])
        ax = rng.uniform(0.1, 0.6, 2) / res
        cv2.ellipse(stain, tuple(int(v) for v in px(c)), tuple(int(v) for v in ax), float(rng.uniform(0, 180)), 0, 360,
                    float(rng.uniform(0.1, 0.35)), -1, cv2.LINE_AA)
    for _ in range(int(s.stains * 6)):
        c = (rng.uniform(x0, x1), rng.uniform(-s.aisle_width / 2, s.aisle_width / 2))
        ax = rng.uniform(0.5, 2.0, 2)
        corners = np.asarray(c) + np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * ax
        poly(stain, corners, float(rng.uniform(-0.12, 0.12)))
    stain = _blur(stain, 0.05 / res)
    tex *= (1.0 - stain)[..., None]

    # markings
    paint = np.zeros((h, w), np.float32)
    lw = s.line_width

    def seg(a, b):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        d = (b - a) / np.linalg.norm(b - a)
        n = np.array([-d[1], d[0]]) * lw / 2
        poly(paint, np.array([a - n, b - n, b + n, a + n]), 1.0)

    for sl in s.slots:
        c = sl.corners  # back-right, mouth-right, mouth-left, back-left
        seg(c[0], c[1])
        seg(c[3], c[2])
        seg(c[0], c[3])
        if s.line_style == "box":
            seg(c[1], c[2])
    if s.kind == "ground" and rng.random() < 0.5:  # dashed centre line of the aisle
        xs = np.arange(x0 + 2, x1 - 2, 3.0)
        for xa in xs:
            seg((xa, 0.0), (xa + 1.5, 0.0))
    wear = np.clip(0.5 + 0.8 * _noise(rng, (h, w), int(0.3 / res)) + 0.5 * _noise(rng, (h, w), int(0.05 / res)), 0, 1)
    alpha = paint * (1.0 - s.line_wear * (1.0 - wear)) * 0.95
    tex = tex * (1 - alpha[..., None]) + np.asarray(s.line_color, np.float32) * alpha[..., None]

    # contact shadows of the boxes
    shadow = np.zeros((h, w), np.float32)
    for b in s.obstacles:
        if b.kind in ("car_body", "pillar", "wall", "obstacle"):
            grow = 0.15 if b.kind == "car_body" else 0.08
            big = Box(b.center, b.yaw, b.length + grow, b.width + grow, 1, 0)
            poly(shadow, big.corners, 0.55 if b.kind == "car_body" else 0.35)
    shadow = _blur(shadow, 0.25 / res)
    tex *= (1.0 - shadow)[..., None]

    # light: level, colour, and pools under the ceiling lamps of a garage
    light = np.asarray(s.light_color, np.float32) * s.light_level
    if s.kind == "underground":
        pool = np.zeros((h, w), np.float32)
        for lx, ly in _lamp_positions(s):
            cv2.circle(pool, tuple(int(v) for v in px((lx, ly))), int(1.5 / res), 1.0, -1)
        pool = _blur(pool, 1.5 / res)
        tex *= (0.7 + 0.6 * np.clip(pool, 0, 1))[..., None]
    tex *= light
    return np.clip(tex * 255, 0, 255).astype(np.uint8)


def _lamp_positions(s: Scene) -> list[tuple[float, float]]:
    x0, x1, _, _ = s.bounds
    step = 4.0 + (s.texture_seed % 3)
    xs = np.arange(x0 + 2, x1 - 1, step)
    rows = [0.0, s.aisle_width / 2 + 2.5, -(s.aisle_width / 2 + 2.5)]
    return [(float(x), y) for x in xs for y in rows]


def ceiling_texture(scene: Scene, res: float, rng: np.random.Generator) -> np.ndarray:
    """(Ht, Wt, 3) uint8 RGB raster of a garage ceiling: concrete, beams, lamps."""
    s = scene
    x0, x1, y0, y1 = s.bounds
    w, h = int(math.ceil((x1 - x0) / res)) + 1, int(math.ceil((y1 - y0) / res)) + 1
    tex = np.empty((h, w, 3), np.float32)
    tex[:] = np.asarray(s.sky_color, np.float32) * 0.75
    tex *= (1 + 0.08 * _noise(rng, (h, w), int(2.0 / res)))[..., None]
    px = lambda xy: (_to_px(s, res, xy) * 16).round().astype(np.int32)  # noqa: E731
    for xb in np.arange(x0, x1, rng.uniform(7.5, 8.5)):  # beams across the aisle
        cv2.fillPoly(tex, [px(np.array([[xb, y0], [xb + 0.4, y0], [xb + 0.4, y1], [xb, y1]]))],
                     tuple(float(v) * 0.55 for v in s.sky_color), cv2.LINE_AA, shift=4)
    for yb in (-1, 1):  # pipes along the rows
        yy = yb * (s.aisle_width / 2 + rng.uniform(0.5, 1.5))
        cv2.fillPoly(tex, [px(np.array([[x0, yy], [x1, yy], [x1, yy + 0.15], [x0, yy + 0.15]]))],
                     (0.35, 0.35, 0.4), cv2.LINE_AA, shift=4)
    tex *= np.asarray(s.light_color, np.float32) * s.light_level
    for lx, ly in _lamp_positions(s):  # lamps are emitters: bright regardless of the light level
        bar = np.array([[lx - 0.6, ly - 0.08], [lx + 0.6, ly - 0.08], [lx + 0.6, ly + 0.08], [lx - 0.6, ly + 0.08]])
        cv2.fillPoly(tex, [px(bar)], (1.0, 1.0, 0.97), cv2.LINE_AA, shift=4)
    return np.clip(tex * 255, 0, 255).astype(np.uint8)

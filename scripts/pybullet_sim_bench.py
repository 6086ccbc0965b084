#!/usr/bin/env python3
"""Peer benchmark: PyBullet (3.2.7) as the headless grasping simulator, at its fastest settings.

What it measures
    The same loop as this project's `target/release/actor bench --steps 1000 --json`
    (actor/src/main.rs `bench`; numbers from common/types/src/config/{env,vision}.rs): one
    environment on one thread, uniform random actions in [-1, 1]^5, episodes of 100 agent
    steps then a reset. One agent step:
      physics     gripper command, inverse kinematics of the TCP goal (current TCP + 0.1 m x
                  action, clipped to the workspace; yaw + pi/4 x action),
                  setJointMotorControlArray(POSITION_CONTROL), 80 x stepSimulation() of 5 ms
                  (0.4 s simulated, 4 solver iterations as ours), contact queries of the
                  fingers with the rocks. As in ours, `physics` includes `ik`.
      ik          calculateInverseKinematics alone (null space: limits and rest pose).
      render      getCameraImage(128, 128, 90 deg fov, near 0.05, far 10) with
                  ER_TINY_RENDERER (CPU, headless), sun-lit, no shadows; the fastest of the
                  flag sets tried at start (`render_flags`, e.g. ER_NO_SEGMENTATION_MASK).
      pointcloud  depth buffer -> metric depth + Gaussian noise (1 mm) -> back-projection
                  with the camera intrinsics -> base frame -> crop to the 0.4 m observation
                  cube -> colour noise -> image-space normals oriented to the camera (numpy).
      octree      16^3 voxel (depth 4) Morton keys of the cropped points, per-leaf mean of the
                  7 features (normal, plane offset, rgb), and the unique keys of depths 3..1
                  (numpy).
      reset       (per agent step, like ours) new rock poses in the spawn box with 0.2 m
                  separation, arm joints at the rest pose + N(0, pi/20) noise, gripper open,
                  random sun and camera mount, settling with the arm still until the rocks
                  rest (at most 3 s, as ours), then the first observation. The first
                  observation's render/pointcloud/octree also count in those stages (as ours).
    World: lunar gravity (-1.625 m/s^2), a 3 m heightfield terrain of 64 x 64 cells (value
    noise + craters, seeded), 4 rocks (ours: 1-4) as convex-hull mesh collision shapes of 24
    jittered, stretched sphere points (radius 18-26 mm, seeded), the KUKA iiwa 7-DOF arm with
    the 2-finger gripper of pybullet_data's kuka_iiwa/kuka_with_gripper2.sdf (ours: 3 fingers;
    `arm` in the output says which model loaded).

Compared with
    target/release/actor bench --steps 1000 --json   (alternately, same machine, medians).
    Both report `steps_per_sec` (wall) and `steps_per_cpu_sec` (this process's CPU time, robust
    to other jobs on the cores).

Install (once; no downloads at run time)
    scripts/bench_peers_install.sh     # creates .bench/pybullet (pybullet 3.2.7, numpy)

Run
    .bench/pybullet/bin/python scripts/pybullet_sim_bench.py [--steps 1000] [--seed 0]

Prints one JSON line on stdout.
"""
import argparse
import json
import math
import os
import time

# One environment on one thread, as ours.
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402
import pybullet as p  # noqa: E402
import pybullet_data  # noqa: E402

# Ours (common/types/src/config/env.rs, vision.rs).
DT, AGENT_STEP, EPISODE_STEPS, SOLVER_ITERATIONS, SETTLE_TIME = 0.005, 0.4, 100, 4, 3.0
SUBSTEPS = round(AGENT_STEP / DT)
GRAVITY = -1.625
TERRAIN_SIZE, TERRAIN_CELLS, GROUND_Z, ROUGHNESS, CRATERS = 3.0, 64, -0.2, 0.03, 6
ROCKS, ROCK_RADIUS, ROCK_DENSITY, ROCK_FRICTION = 4, (0.018, 0.026), (1500, 3000), (0.6, 1.0)
SPAWN_CENTER, SPAWN_SIZE, MIN_SEPARATION = (0.5, 0.0, -0.12), (0.25, 0.25, 0.1), 0.2
JOINT_NOISE_STD, FINGER_OPEN, FINGER_CLOSED = math.pi / 20, 0.0, 0.3
TRANSLATION_SCALE, YAW_SCALE = 0.1, math.pi / 4
WORKSPACE_CENTER, WORKSPACE_SIZE = np.array([0.45, 0.0, 0.07]), np.array([0.35, 0.35, 0.52])
WIDTH = HEIGHT = 128
FOV, NEAR, FAR = 90.0, 0.05, 10.0
DEPTH_NOISE, COLOR_NOISE = 0.001, 0.001
MOUNTS = [(0.13, y, z) for y in (-0.05, 0.0, 0.05) for z in (0.06, 0.07, 0.08)]
TARGET = (0.5, 0.0, -0.12)
VOLUME_MIN, VOLUME_EDGE, DEPTH = np.array([0.3, -0.2, -0.28], np.float32), 0.4, 4
RES = 1 << DEPTH
# The KUKA iiwa's rest pose of pybullet's KukaGymEnv (gripper pointing down); ours' initial
# joints are another arm's.
REST = [0.006418, 0.413184, -0.011401, -1.589317, 0.005379, 1.137684, -0.006539]
ARM_FORCE, FINGER_FORCE = 200.0, 2.5


def value_noise(rng, cells, n):
    """Bilinear value noise on an n x n grid from a (cells+1)^2 lattice, in [-1, 1]."""
    lattice = rng.uniform(-1, 1, (cells + 1, cells + 1))
    t = np.linspace(0, cells, n)
    i = np.minimum(t.astype(int), cells - 1)
    f = t - i
    a = lattice[i][:, i] * (1 - f)[None, :] + lattice[i][:, i + 1] * f[None, :]
    b = lattice[i + 1][:, i] * (1 - f)[None, :] + lattice[i + 1][:, i + 1] * f[None, :]
    return a * (1 - f)[:, None] + b * f[:, None]


def terrain_heights(rng):
    n = TERRAIN_CELLS + 1
    h = sum(a * value_noise(rng, c, n) for c, a in ((4, 1.0), (12, 0.35), (40, 0.1)))
    h *= ROUGHNESS
    xs = np.linspace(-TERRAIN_SIZE / 2, TERRAIN_SIZE / 2, n)
    x, y = np.meshgrid(xs, xs)
    for _ in range(rng.integers(CRATERS // 2, CRATERS + 1)):
        r = rng.uniform(0.1, 0.6)
        cx, cy = rng.uniform(-0.5, 0.5, 2) * TERRAIN_SIZE
        d = np.hypot(x - cx, y - cy) / r
        # A bowl with a rim.
        h += np.where(d < 1, d * d - 1, 0.3 * np.exp(-((d - 1) / 0.3) ** 2)) * r * rng.uniform(
            0.08, 0.2)
    return h


def rock_points(rng):
    """24 Fibonacci-sphere directions, jittered and stretched (ours' rock generator)."""
    k = np.arange(24)
    z = 1 - 2 * (k + 0.5) / 24
    phi = k * 2.399963
    r = np.sqrt(1 - z * z)
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    stretch = np.array([rng.uniform(0.85, 1.15), rng.uniform(0.8, 1.1), rng.uniform(0.65, 0.95)])
    pts = d * stretch * rng.uniform(*ROCK_RADIUS) * rng.uniform(0.75, 1.1, (24, 1))
    return pts - pts.mean(0)


def hull_triangles(pts):
    """Outward triangles of the convex hull of a few points (brute force over all triples)."""
    n = len(pts)
    tri = np.array([(i, j, k) for i in range(n) for j in range(i + 1, n)
                    for k in range(j + 1, n)])
    a, b, c = pts[tri[:, 0]], pts[tri[:, 1]], pts[tri[:, 2]]
    nrm = np.cross(b - a, c - a)
    side = np.einsum("tpk,tk->tp", pts[None] - a[:, None], nrm)
    eps = 1e-12
    out = np.all(side <= eps, 1)
    inw = np.all(side >= -eps, 1)
    faces = np.concatenate([tri[out], tri[inw][:, [0, 2, 1]]])
    return faces.reshape(-1).tolist()


def morton(ix, iy, iz):
    key = np.zeros_like(ix)
    for b in range(DEPTH):
        key |= (((ix >> b) & 1) << (3 * b)) | (((iy >> b) & 1) << (3 * b + 1)) | (
            ((iz >> b) & 1) << (3 * b + 2))
    return key


class Env:
    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)
        p.connect(p.DIRECT)
        p.setAdditionalSearchPath(pybullet_data.getDataPath())
        p.setGravity(0, 0, GRAVITY)
        p.setTimeStep(DT)
        p.setPhysicsEngineParameter(numSolverIterations=SOLVER_ITERATIONS)
        # Terrain: PyBullet centres a heightfield on its AABB, hence the base offset.
        h = terrain_heights(self.rng)
        self.heights = h
        n = TERRAIN_CELLS + 1
        shape = p.createCollisionShape(
            p.GEOM_HEIGHTFIELD, meshScale=[TERRAIN_SIZE / TERRAIN_CELLS] * 2 + [1],
            heightfieldData=h.reshape(-1).tolist(), numHeightfieldRows=n,
            numHeightfieldColumns=n)
        self.terrain = p.createMultiBody(
            0, shape, basePosition=[0, 0, GROUND_Z + (h.min() + h.max()) / 2])
        p.changeVisualShape(self.terrain, -1, rgbaColor=[0.55, 0.53, 0.5, 1])
        p.changeDynamics(self.terrain, -1, lateralFriction=0.9)
        # Arm.
        try:
            self.arm = p.loadSDF("kuka_iiwa/kuka_with_gripper2.sdf")[0]
            self.arm_name = "kuka_iiwa/kuka_with_gripper2.sdf (7 DOF + 2-finger gripper)"
            self.fingers = [8, 11, 10, 13]
        except p.error:
            self.arm = p.loadURDF("kuka_iiwa/model.urdf", useFixedBase=True)
            self.arm_name = "kuka_iiwa/model.urdf (7 DOF, no gripper)"
            self.fingers = []
        p.resetBasePositionAndOrientation(self.arm, [0, 0, 0], [0, 0, 0, 1])
        self.ee = 6
        info = [p.getJointInfo(self.arm, j) for j in range(7)]
        self.ll = [i[8] for i in info]
        self.ul = [i[9] for i in info]
        self.jr = [u - lo for lo, u in zip(self.ll, self.ul)]
        self.set_arm(REST)
        # The TCP: between the finger tips, below the flange (pointing down).
        ee = np.array(p.getLinkState(self.arm, self.ee)[0])
        tips = [np.array(p.getLinkState(self.arm, j)[0]) for j in (10, 13)] if self.fingers \
            else [ee]
        self.tcp_offset = float(ee[2] - np.mean(tips, 0)[2])
        # Rocks.
        self.rocks = []
        for _ in range(ROCKS):
            pts = rock_points(self.rng)
            cs = p.createCollisionShape(p.GEOM_MESH, vertices=pts.tolist())
            # The tiny renderer draws no vertices-only hull: a visual mesh of its triangles.
            g = self.rng.uniform(0.3, 0.7)
            vs = p.createVisualShape(p.GEOM_MESH, vertices=pts.tolist(),
                                     indices=hull_triangles(pts), rgbaColor=[g, g, 0.95 * g, 1])
            volume = 4 / 3 * math.pi * np.prod(np.ptp(pts, 0) / 2)
            body = p.createMultiBody(volume * self.rng.uniform(*ROCK_DENSITY), cs, vs,
                                     basePosition=[0, 0, 1])
            p.changeDynamics(body, -1, lateralFriction=self.rng.uniform(*ROCK_FRICTION),
                             linearDamping=0.1, angularDamping=0.1)
            self.rocks.append((body, float(np.linalg.norm(pts, axis=1).max())))
        self.proj = p.computeProjectionMatrixFOV(FOV, WIDTH / HEIGHT, NEAR, FAR)
        self.f = WIDTH / (2 * math.tan(math.radians(FOV) / 2))
        u = np.arange(WIDTH) + 0.5 - WIDTH / 2
        v = np.arange(HEIGHT) + 0.5 - HEIGHT / 2
        # Camera-frame rays (OpenGL: x right, y up, z backwards), per unit depth.
        self.ray_x = ((u[None, :] / self.f) * np.ones((HEIGHT, 1))).astype(np.float32)
        self.ray_y = (-(v[:, None] / self.f) * np.ones((1, WIDTH))).astype(np.float32)
        self.flags = 0
        self.t = dict.fromkeys(("physics", "ik", "render", "pointcloud", "octree"), 0.0)

    def set_arm(self, q):
        for j, v in enumerate(q):
            p.resetJointState(self.arm, j, v)
        for j in self.fingers:
            p.resetJointState(self.arm, j, 0.0)
        p.setJointMotorControlArray(self.arm, list(range(7)), p.POSITION_CONTROL,
                                    targetPositions=list(q), forces=[ARM_FORCE] * 7)
        self.command_gripper(False)

    def command_gripper(self, closed):
        if not self.fingers:
            return
        a = FINGER_CLOSED if closed else FINGER_OPEN
        p.setJointMotorControlArray(self.arm, self.fingers, p.POSITION_CONTROL,
                                    targetPositions=[-a, a, 0.0, 0.0],
                                    forces=[FINGER_FORCE] * 4)

    def ground_at(self, x, y):
        n = TERRAIN_CELLS + 1
        i = int(np.clip((y + TERRAIN_SIZE / 2) / TERRAIN_SIZE * (n - 1), 1, n - 2))
        j = int(np.clip((x + TERRAIN_SIZE / 2) / TERRAIN_SIZE * (n - 1), 1, n - 2))
        return GROUND_Z + self.heights[i - 1:i + 2, j - 1:j + 2].max()

    def reset(self):
        rng = self.rng
        q = np.array(REST) + rng.normal(0, JOINT_NOISE_STD, 7)
        q = np.clip(q, self.ll, self.ul)
        self.set_arm(q)
        self.q0 = q
        self.closed = False
        self.yaw = 0.0
        c, h = np.array(SPAWN_CENTER), np.array(SPAWN_SIZE) / 2
        placed, sep = [], MIN_SEPARATION
        for body, extent in self.rocks:
            for _ in range(100):
                xy = c[:2] + rng.uniform(-h[:2], h[:2])
                if all(np.hypot(*(xy - o)) >= sep for o in placed):
                    break
                sep *= 0.95
            placed.append(xy)
            z = max(c[2] + rng.uniform(-h[2], h[2]), self.ground_at(*xy) + extent + 0.002)
            quat = rng.normal(size=4)
            p.resetBasePositionAndOrientation(body, [xy[0], xy[1], z], quat / np.linalg.norm(quat))
            p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0])
        # Sun and camera of the episode.
        az, sz = rng.uniform(0, 2 * math.pi), -rng.uniform(0.1, 0.5)
        hz = math.sqrt(1 - sz * sz)
        # getCameraImage wants the direction towards the light.
        self.light = [-hz * math.cos(az), -hz * math.sin(az), -sz]
        eye = MOUNTS[rng.integers(len(MOUNTS))]
        self.view = p.computeViewMatrix(eye, TARGET, [0, 0, 1])
        self.cam_to_world = np.linalg.inv(np.array(self.view).reshape(4, 4).T).astype(np.float32)
        self.eye = np.array(eye, np.float32)
        # Settle with the arm still: until every rock rests (after 20 steps) or 3 s.
        for i in range(round(SETTLE_TIME / DT)):
            p.stepSimulation()
            if i > 20 and i % 10 == 0 and all(
                    max(map(abs, p.getBaseVelocity(b)[0] + p.getBaseVelocity(b)[1])) < 0.01
                    for b, _ in self.rocks):
                break
        self.steps = 0
        return self.observe()

    def tcp(self):
        s = p.getLinkState(self.arm, self.ee)
        return np.array(s[0]) - [0, 0, self.tcp_offset], s[1]

    def step(self, action):
        t0 = time.perf_counter()
        if action[0] < 0:
            self.closed = True
        elif action[0] > 0:
            self.closed = False
        self.command_gripper(self.closed)
        pos, _ = self.tcp()
        lo, hi = WORKSPACE_CENTER - WORKSPACE_SIZE / 2, WORKSPACE_CENTER + WORKSPACE_SIZE / 2
        goal = np.clip(pos + action[1:4] * TRANSLATION_SCALE, lo, hi)
        self.yaw += action[4] * YAW_SCALE
        orn = p.getQuaternionFromEuler([0, -math.pi, self.yaw])
        t1 = time.perf_counter()
        q = p.calculateInverseKinematics(
            self.arm, self.ee, (goal + [0, 0, self.tcp_offset]).tolist(), orn,
            lowerLimits=self.ll, upperLimits=self.ul, jointRanges=self.jr, restPoses=REST)
        self.t["ik"] += time.perf_counter() - t1
        p.setJointMotorControlArray(self.arm, list(range(7)), p.POSITION_CONTROL,
                                    targetPositions=q[:7], forces=[ARM_FORCE] * 7)
        for _ in range(SUBSTEPS):
            p.stepSimulation()
        # Contact analysis: which rocks the fingers touch (ours' curriculum does the same).
        self.touching = [bool(p.getContactPoints(self.arm, b)) for b, _ in self.rocks]
        self.t["physics"] += time.perf_counter() - t0
        self.steps += 1
        obs = self.observe()
        return obs, self.steps >= EPISODE_STEPS

    def render(self, flags):
        _, _, rgb, depth, _ = p.getCameraImage(
            WIDTH, HEIGHT, self.view, self.proj, lightDirection=self.light, shadow=0,
            renderer=p.ER_TINY_RENDERER, flags=flags)
        return (np.asarray(rgb, np.uint8).reshape(HEIGHT, WIDTH, 4),
                np.asarray(depth, np.float32).reshape(HEIGHT, WIDTH))

    def observe(self):
        rng = self.rng
        t0 = time.perf_counter()
        rgb, buf = self.render(self.flags)
        t1 = time.perf_counter()
        # Metric depth along the optical axis (+ noise); no return at the far plane.
        z = FAR * NEAR / (FAR - (FAR - NEAR) * buf)
        z += DEPTH_NOISE * rng.standard_normal(z.shape, dtype=np.float32)
        # Back-projection straight into the base frame (camera: x right, y up, z back).
        m = self.cam_to_world
        x, y = self.ray_x * z, self.ray_y * z
        world = np.empty((HEIGHT + 2, WIDTH + 2, 3), np.float32)  # 1-pixel border for normals
        world[0], world[-1], world[:, 0], world[:, -1] = np.nan, np.nan, np.nan, np.nan
        for c in range(3):
            world[1:-1, 1:-1, c] = m[c, 0] * x + m[c, 1] * y - m[c, 2] * z + m[c, 3]
        inner = world[1:-1, 1:-1]
        rel = (inner - VOLUME_MIN) * (1 / VOLUME_EDGE)
        keep = (buf < 0.9999) & np.all((rel >= 0) & (rel < 1), -1)
        iy, ix = np.nonzero(keep)
        iy1, ix1 = iy + 1, ix + 1
        pts, rel = inner[iy, ix], rel[iy, ix]
        # Image-space normals (central differences of neighbours), towards the camera.
        dx = world[iy1, ix1 + 1] - world[iy1, ix1 - 1]
        dy = world[iy1 + 1, ix1] - world[iy1 - 1, ix1]
        nrm = np.cross(dx, dy)
        nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True) + 1e-12
        nrm = np.nan_to_num(nrm)  # at the image border
        nrm *= np.where(np.sum(nrm * (self.eye - pts), 1) < 0, -1, 1).astype(np.float32)[:, None]
        col = rgb[iy, ix, :3].astype(np.float32) * (1 / 255)
        col += COLOR_NOISE * rng.standard_normal(col.shape, dtype=np.float32)
        np.clip(col, 0, 1, out=col)
        t2 = time.perf_counter()
        # Octree: depth-4 leaves (16^3 Morton keys) with mean features, and depths 3..1.
        ijk = np.minimum((rel * RES).astype(np.int64), RES - 1)
        keys = morton(ijk[:, 0], ijk[:, 1], ijk[:, 2])
        leaves, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
        feats = np.concatenate([nrm, -np.sum(nrm * pts, 1, keepdims=True), col], 1)
        mean = np.stack([np.bincount(inv, feats[:, c], len(leaves)) for c in range(7)], 1)
        mean /= counts[:, None]
        levels = [leaves] + [np.unique(leaves >> (3 * k)) for k in range(1, DEPTH)]
        t3 = time.perf_counter()
        self.t["render"] += t1 - t0
        self.t["pointcloud"] += t2 - t1
        self.t["octree"] += t3 - t2
        return leaves.astype(np.uint16), mean.astype(np.float32), levels


def rss_mb():
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    env = Env(args.seed)
    env.reset()
    # The fastest render flags (a few frames each, before the timed loop).
    candidates = {"none": 0, "ER_NO_SEGMENTATION_MASK": p.ER_NO_SEGMENTATION_MASK}
    trial = {}
    for name, flags in candidates.items():
        env.render(flags)
        t = time.perf_counter()
        for _ in range(10):
            env.render(flags)
        trial[name] = (time.perf_counter() - t) / 10 * 1e3
    flags_name = min(trial, key=trial.get)
    env.flags = candidates[flags_name]
    env.t = dict.fromkeys(env.t, 0.0)

    rng = np.random.default_rng(args.seed ^ 0x5EED)
    episodes, reset_s, leaves = 0, 0.0, 0
    cpu0, t0 = time.process_time(), time.perf_counter()
    for _ in range(args.steps):
        (keys, _, _), done = env.step(rng.uniform(-1, 1, 5))
        leaves += len(keys)
        if done:
            t = time.perf_counter()
            env.reset()
            reset_s += time.perf_counter() - t
            episodes += 1
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    per = lambda s: s * 1e3 / max(args.steps, 1)  # noqa: E731
    import importlib.metadata

    print(json.dumps({
        "peer": "pybullet",
        "version": importlib.metadata.version("pybullet"),
        "steps": args.steps,
        "episodes": episodes,
        "wall_s": wall,
        "steps_per_sec": args.steps / wall,
        "cpu_s": cpu,
        "steps_per_cpu_sec": args.steps / cpu if cpu > 0 else 0.0,
        "breakdown_ms": {
            "physics": per(env.t["physics"]),
            "ik": per(env.t["ik"]),
            "render": per(env.t["render"]),
            "pointcloud": per(env.t["pointcloud"]),
            "octree": per(env.t["octree"]),
            "reset": per(reset_s),
        },
        "physics_substeps_per_step": SUBSTEPS,
        "renderer": "tiny",
        "render_flags": flags_name,
        "render_flag_trial_ms": trial,
        "arm": env.arm_name,
        "rocks": ROCKS,
        "mean_leaves": leaves / max(args.steps, 1),
        "rss_mb": rss_mb(),
    }))


if __name__ == "__main__":
    main()

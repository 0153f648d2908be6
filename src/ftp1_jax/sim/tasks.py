"""The six benchmark tasks: per-episode randomisation, instruction and success predicate.

Tasks are modelled on UniVTAC's (chen2026univtac) with box geometry (the shared scene is boxes only). Each
``sample`` draws what matters for touch: object size and mass, friction, clearance, and a hole/slot/board
offset of a few millimetres that the cameras cannot resolve (about 3-4 mm per pixel at 224 px). Predicates use
privileged state; every check returns ``(status, reason)`` with status ``running``, ``success`` or ``fail``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from ftp1_jax.sim import scene

WALL_T = 0.01  # half thickness of hole walls (m)
PENETRATION_LIMIT = 0.012  # m: deeper than this between a pad and the object is a physics blow-up
OVERPRESS_LIMIT = 0.006  # m: gel over-press (lift_can early stop)
WORKSPACE = 0.45  # m: |x|, |y| beyond this (or z < -0.05) means the object left the table


@dataclasses.dataclass
class Episode:
    """One sampled episode. ``overrides`` are unbatched model fields (see ``env.OVERRIDE_FIELDS``), ``qpos``
    (nq,) the initial state, ``info`` the task's privileged parameters (floats / small arrays)."""

    task: str
    seed: int
    overrides: dict[str, np.ndarray]
    qpos: np.ndarray
    info: dict
    instruction: str
    horizon: int


@dataclasses.dataclass(frozen=True)
class Task:
    """A task: ``sample(rng, ep)`` fills an Episode; ``check(info, priv, acc)`` judges one env's privileged
    state (numpy, unbatched) with a per-episode accumulator dict ``acc`` it may update."""

    name: str
    horizon: int
    sample: Callable
    check: Callable
    description: str


# ---------------------------------------------------------------------------------------------------------
# helpers


def _new_episode(name: str, seed: int, defaults: dict[str, np.ndarray], nq: int, horizon: int) -> Episode:
    ov = {k: v.copy() for k, v in defaults.items()}
    return Episode(name, seed, ov, np.zeros(nq, np.float32), {}, "", horizon)


def _set_box(ep: Episode, ids: scene.SceneIds, g: int, pos, half, rgba=None) -> None:
    ep.overrides["geom_pos"][g] = pos
    ep.overrides["geom_size"][g] = half
    if rgba is not None:
        ep.overrides["geom_rgba"][g] = rgba


def _set_object(ep: Episode, ids: scene.SceneIds, pos, half, mass: float, rgba) -> None:
    ep.overrides["geom_size"][ids.obj_geom] = half
    ep.overrides["geom_rgba"][ids.obj_geom] = rgba
    ep.overrides["body_mass"][ids.obj_body] = mass
    ep.overrides["body_inertia"][ids.obj_body] = scene.box_inertia(
        np.float32(mass), np.asarray(half, np.float32)
    )
    q = ep.qpos
    q[ids.obj_qpos : ids.obj_qpos + 3] = pos
    q[ids.obj_qpos + 3 : ids.obj_qpos + 7] = (1, 0, 0, 0)


def _set_gripper(ep: Episode, ids: scene.SceneIds, pos) -> None:
    ep.qpos[list(ids.wrist_qpos)] = pos
    ep.qpos[list(ids.finger_qpos)] = scene.MAX_OPENING / 2


def _hole_walls(ep: Episode, ids: scene.SceneIds, center, inner_half_xy, height: float, rgba) -> None:
    """Four walls (fixtures 1-4) around a rectangular hole of inner half size (hx, hy), standing on the table."""
    cx, cy = center
    hx, hy = inner_half_xy
    hz = height / 2
    t = WALL_T
    _set_box(ep, ids, ids.fixture_geoms[1], (cx - hx - t, cy, hz), (t, hy + 2 * t, hz), rgba)
    _set_box(ep, ids, ids.fixture_geoms[2], (cx + hx + t, cy, hz), (t, hy + 2 * t, hz), rgba)
    _set_box(ep, ids, ids.fixture_geoms[3], (cx, cy - hy - t, hz), (hx, t, hz), rgba)
    _set_box(ep, ids, ids.fixture_geoms[4], (cx, cy + hy + t, hz), (hx, t, hz), rgba)


def _pair_friction(ep: Episode, pairs, mu: float) -> None:
    for p in pairs:
        ep.overrides["pair_friction"][p, :2] = mu


def _common_failure(priv: dict) -> tuple[str, str] | None:
    if not bool(priv["finite"]):
        return "fail", "physics_nan"
    if float(np.max(priv["pad_penetration"])) > PENETRATION_LIMIT:
        return "fail", "physics_penetration"
    p = priv["obj_pos"]
    if abs(p[0]) > WORKSPACE or abs(p[1]) > WORKSPACE or p[2] < -0.05:
        return "fail", "object_left_workspace"
    return None


def _bottom_z(priv: dict, half_z: float) -> float:
    return float(priv["obj_pos"][2] - half_z * abs(priv["obj_zaxis"][2]))


def _held(priv: dict, thr: float = 0.3) -> bool:
    f = np.abs(priv["pad_force"][:, 1])
    touching = np.asarray(priv["contact_area"]) > 0.01
    return bool(f[0] > thr and f[1] > thr and touching.all())


# ---------------------------------------------------------------------------------------------------------
# insert_hole / insert_tube


def _insert_sample(name: str, peg_half, clearance, wall_h: float, rgba):
    def sample(rng: np.random.Generator, ep: Episode, ids: scene.SceneIds) -> None:
        half = np.array(peg_half) * rng.uniform(0.9, 1.1, 3)
        c = rng.uniform(*clearance)
        hole = np.array([rng.uniform(0.07, 0.13), rng.uniform(-0.06, 0.06)])
        start = np.array([rng.uniform(-0.13, -0.06), rng.uniform(-0.06, 0.06), half[2]])
        _set_object(ep, ids, start, half, rng.uniform(0.05, 0.15), rgba)
        _hole_walls(ep, ids, hole, half[:2] + c, wall_h, (0.55, 0.45, 0.35, 1))
        mu = rng.uniform(0.4, 0.9)
        _pair_friction(ep, ids.obj_pairs, mu)
        _set_gripper(ep, ids, (rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.2))
        what = "peg" if name == "insert_hole" else "tube"
        target = "hole" if name == "insert_hole" else "socket"
        ep.instruction = f"insert the {what} into the {target}."
        ep.info.update(
            obj_half=half,
            hole=hole,
            clearance=c,
            wall_h=wall_h,
            friction=mu,
            hole_estimate=hole + rng.uniform(-0.003, 0.003, 2),  # what a camera-level estimate knows
        )

    return sample


def _insert_check(xy_tol: float, depth: float, cos_min: float, slip_max: float):
    def check(info: dict, priv: dict, acc: dict) -> tuple[str, str]:
        bad = _common_failure(priv)
        if bad:
            return bad
        half = info["obj_half"]
        rel = float(priv["obj_pos"][2] - priv["wrist_pos"][2])
        if _held(priv):
            acc.setdefault("grasp_rel_z", rel)
            if abs(rel - acc["grasp_rel_z"]) > slip_max:
                return "fail", "in_hand_slip"
        err = float(np.linalg.norm(priv["obj_pos"][:2] - info["hole"]))
        bottom = _bottom_z(priv, half[2])
        if err < xy_tol and bottom < info["wall_h"] - depth and priv["obj_zaxis"][2] > cos_min:
            return "success", ""
        return "running", "timeout_not_inserted"

    return check


# ---------------------------------------------------------------------------------------------------------
# pull_out_key


def _key_sample(rng: np.random.Generator, ep: Episode, ids: scene.SceneIds) -> None:
    # 12 mm thick (a key with a moulded head): the fingers close to 0 mm at most, so the grip on a 7 mm key
    # saturated near 10 N; 12 mm (+-10 %) leaves room to squeeze to 16-20 N
    half = np.array([0.011, 0.006, 0.032]) * rng.uniform(0.9, 1.1, 3)
    slot = np.array([rng.uniform(-0.05, 0.08), rng.uniform(-0.06, 0.06)])
    c = rng.uniform(0.0003, 0.0008)
    # The force needed to draw the key (lock detent + slot friction, 1.5-9 N) is invisible to a camera. The
    # shared scene has no spring, so it is modelled as the key's effective mass (0.15-0.9 kg); with a
    # randomised pad-key friction (0.35-0.7, polished metal) the default 8 N grip holds only part of the
    # keys, so the grip must be raised until the key stops slipping between the pads (felt by touch).
    mass = rng.uniform(0.15, 0.9)
    _set_object(ep, ids, (slot[0], slot[1], half[2]), half, mass, (0.85, 0.7, 0.2, 1))
    _hole_walls(ep, ids, slot, half[:2] + c, 0.03, (0.3, 0.3, 0.32, 1))
    mu = rng.uniform(1.5, 2.0)  # high friction in the slot, as UniVTAC's key
    _pair_friction(ep, ids.obj_pairs, mu)
    pad_mu = rng.uniform(0.35, 0.7)
    _pair_friction(ep, ids.pad_pairs, pad_mu)
    _set_gripper(ep, ids, (rng.uniform(-0.1, 0.1), rng.uniform(-0.05, 0.05), 0.2))
    ep.instruction = "pull the key out of the slot."
    ep.info.update(
        obj_half=half,
        slot=slot,
        slot_estimate=slot + rng.uniform(-0.003, 0.003, 2),
        friction=mu,
        pad_friction=pad_mu,
        mass=float(mass),
    )


def _key_check(info: dict, priv: dict, acc: dict) -> tuple[str, str]:
    bad = _common_failure(priv)
    if bad:
        return bad
    gap = float(priv["wrist_pos"][2] - priv["obj_pos"][2])
    if priv["obj_pos"][2] > 0.09 and priv["obj_zaxis"][2] > 0.965 and gap < 0.14:
        return "success", ""
    return "running", "timeout_key_not_out"


# ---------------------------------------------------------------------------------------------------------
# lift_can


def _can_sample(rng: np.random.Generator, ep: Episode, ids: scene.SceneIds) -> None:
    w = float(rng.choice([0.02, 0.025, 0.03]))  # can widths 4 / 5 / 6 cm
    half = np.array([w, w, rng.uniform(0.045, 0.06)])
    pos = (rng.uniform(-0.1, 0.1), rng.uniform(-0.08, 0.08), half[2])
    # Mass (empty to full, 0.2-1.0 kg) and pad friction (0.3-0.8, a wet or oily can) are what a camera cannot
    # see: the default 8 N grip holds only part of them, so the grip must be raised until the can stops
    # slipping in the hand (felt by the pads / F-T), up to 22 N.
    _set_object(ep, ids, pos, half, rng.uniform(0.2, 1.0), (0.75, 0.15, 0.15, 1))
    mu = rng.uniform(0.3, 0.8)
    _pair_friction(ep, ids.pad_pairs, mu)
    _set_gripper(ep, ids, (rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.22))
    ep.instruction = "lift the can."
    ep.info.update(obj_half=half, friction=mu, mass=float(ep.overrides["body_mass"][ids.obj_body]))


def _can_check(info: dict, priv: dict, acc: dict) -> tuple[str, str]:
    bad = _common_failure(priv)
    if bad:
        return bad
    if float(np.max(priv["pad_penetration"])) > OVERPRESS_LIMIT:
        return "fail", "gel_overpress"
    rel = float(priv["obj_pos"][2] - priv["wrist_pos"][2])
    if _held(priv):
        acc.setdefault("grasp_rel_z", rel)
    if "grasp_rel_z" in acc and abs(rel - acc["grasp_rel_z"]) > 0.05:
        return "fail", "in_hand_slip"
    if _bottom_z(priv, info["obj_half"][2]) > 0.05 and priv["obj_zaxis"][2] > 0.99 and _held(priv):
        return "success", ""
    return "running", "timeout_not_lifted"


# ---------------------------------------------------------------------------------------------------------
# put_bottle


def _bottle_sample(rng: np.random.Generator, ep: Episode, ids: scene.SceneIds) -> None:
    half = np.array([0.017, 0.017, 0.07]) * rng.uniform(0.9, 1.1, 3)
    shelf_h = rng.uniform(0.03, 0.06)
    shelf = np.array([rng.uniform(0.07, 0.12), rng.uniform(-0.05, 0.05)])
    _set_box(
        ep,
        ids,
        ids.fixture_geoms[0],
        (shelf[0], shelf[1], shelf_h / 2),
        (0.05, 0.06, shelf_h / 2),
        (0.45, 0.35, 0.25, 1),
    )
    pos = (rng.uniform(-0.13, -0.07), rng.uniform(-0.06, 0.06), half[2])
    _set_object(ep, ids, pos, half, rng.uniform(0.1, 0.3), (0.2, 0.65, 0.3, 1))
    mu = rng.uniform(0.5, 1.0)
    _pair_friction(ep, ids.obj_pairs, mu)
    _set_gripper(ep, ids, (rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.25))
    ep.instruction = "put the bottle on the shelf."
    ep.info.update(
        obj_half=half, shelf=shelf, shelf_h=shelf_h, shelf_h_estimate=shelf_h + rng.uniform(-0.006, 0.006)
    )


def _bottle_check(info: dict, priv: dict, acc: dict) -> tuple[str, str]:
    bad = _common_failure(priv)
    if bad:
        return bad
    d = priv["obj_pos"][:2] - info["shelf"]
    dz = _bottom_z(priv, info["obj_half"][2]) - info["shelf_h"]
    placed = abs(d[0]) < 0.02 and abs(d[1]) < 0.1 and abs(dz) < 0.02 and priv["obj_zaxis"][2] > 0.965
    released = (
        float(np.max(np.abs(priv["pad_force"][:, 1]))) < 0.2
        and priv["opening"] > 2 * info["obj_half"][1] + 0.004
    )
    if placed and released:
        return "success", ""
    return "running", "timeout_not_placed"


# ---------------------------------------------------------------------------------------------------------
# wipe_board (force-controlled)

WIPE_STRIPS = 6
WIPE_HOLD_STEPS = 2


def _wipe_sample(rng: np.random.Generator, ep: Episode, ids: scene.SceneIds) -> None:
    half = np.array([0.018, 0.014, 0.015]) * rng.uniform(0.9, 1.1, 3)
    board = np.array([rng.uniform(0.0, 0.08), rng.uniform(-0.05, 0.05)])
    top = 0.02 + rng.uniform(-0.005, 0.005)  # board height offset the cameras cannot resolve
    bh = (scene.BOARD_HALF[0], scene.BOARD_HALF[1], top / 2)
    _set_box(ep, ids, ids.fixture_geoms[0], (board[0], board[1], top / 2), bh, (0.95, 0.95, 0.97, 1))
    ep.overrides["site_pos"][0] = (board[0], board[1], top)
    pos = (rng.uniform(-0.14, -0.11), rng.uniform(-0.06, 0.06), half[2])
    _set_object(ep, ids, pos, half, rng.uniform(0.05, 0.12), (0.15, 0.2, 0.6, 1))
    mu = rng.uniform(0.3, 0.6)
    ep.overrides["pair_friction"][ids.obj_pairs[1], :2] = mu
    _set_gripper(ep, ids, (rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), 0.2))
    force = float(np.round(rng.uniform(3.0, 8.0), 1))
    ep.instruction = f"wipe the board pressing with {force:.1f} N."
    ep.info.update(
        obj_half=half,
        board=board,
        board_top=top,
        board_half=np.array(bh[:2]),
        force=force,
        friction=mu,
        board_top_estimate=0.02,
    )


def _wipe_check(info: dict, priv: dict, acc: dict) -> tuple[str, str]:
    bad = _common_failure(priv)
    if bad:
        return bad
    f = float(priv["board_force"])
    target = info["force"]
    strips = acc.setdefault("strips", np.zeros(WIPE_STRIPS, np.int32))
    rel = (priv["obj_pos"][0] - info["board"][0] + info["board_half"][0]) / (2 * info["board_half"][0])
    if f > 2.0 * target + 2.0:
        return "fail", "force_too_high"
    if 0.0 <= rel < 1.0 and abs(f - target) < 0.25 * target:
        strips[int(rel * WIPE_STRIPS)] += 1
    if np.all(strips >= WIPE_HOLD_STEPS):
        return "success", ""
    return "running", "timeout_board_not_wiped"


TASKS: dict[str, Task] = {
    "insert_hole": Task(
        "insert_hole",
        300,
        _insert_sample("insert_hole", (0.011, 0.011, 0.04), (0.0008, 0.0016), 0.05, (0.2, 0.45, 0.8, 1)),
        _insert_check(0.01, 0.04, 0.99, 0.04),
        "grasp a square peg and insert it into a hole (0.8-1.6 mm clearance)",
    ),
    "insert_tube": Task(
        "insert_tube",
        300,
        _insert_sample("insert_tube", (0.0075, 0.0075, 0.055), (0.0005, 0.0011), 0.06, (0.8, 0.8, 0.85, 1)),
        _insert_check(0.005, 0.03, 0.965, 0.03),
        "grasp a thin tube and insert it 3 cm deep into a socket (0.5-1.1 mm)",
    ),
    "pull_out_key": Task(
        "pull_out_key",
        150,
        _key_sample,
        _key_check,
        "grasp a key in a tight high-friction slot and pull it out",
    ),
    "lift_can": Task(
        "lift_can", 150, _can_sample, _can_check, "grasp a can of 4/5/6 cm without over-pressing and lift it"
    ),
    "put_bottle": Task(
        "put_bottle",
        250,
        _bottle_sample,
        _bottle_check,
        "carry a bottle onto a shelf of unknown height and release it upright",
    ),
    "wipe_board": Task(
        "wipe_board",
        400,
        _wipe_sample,
        _wipe_check,
        "wipe across a board with the pressing force given in the instruction",
    ),
}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)


def get_task(name: str) -> Task:
    """The task called ``name``; raises ValueError listing the known tasks otherwise."""
    if name not in TASKS:
        raise ValueError(f"unknown sim task {name!r}; expected one of {list(TASK_NAMES)}")
    return TASKS[name]


def sample_episode(
    task: Task, seed: int, defaults: dict[str, np.ndarray], ids: scene.SceneIds, nq: int
) -> Episode:
    """Draw the episode of ``task`` for ``seed`` (deterministic)."""
    ep = _new_episode(task.name, seed, defaults, nq, task.horizon)
    task.sample(np.random.default_rng([seed, TASK_NAMES.index(task.name)]), ep, ids)
    return ep

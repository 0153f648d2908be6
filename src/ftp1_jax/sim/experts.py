"""Scripted experts (one per task) with privileged state and reactive use of contact.

An expert is a small state machine per environment. It reads the privileged dict of the env (true object
pose, fixture parameters, and the same contact signals the sensors see: pad forces, wrist F/T) and returns an
absolute wrist-position target (3,) and a gripper opening (m). Reactive behaviour, shared by all tasks:
- closing: the gripper closes in small steps until both pads register contact, then squeezes to a target
  grip force (position control with a known finger stiffness);
- slip: if the object slides in the hand while lifting, the grip force is raised (up to a limit);
- descent: lowering slows down near the expected contact and stops on a wrist-F/T force threshold;
- insertion: when the peg is blocked above the hole, the expert backs off and tries the next point of a
  spiral search around its camera-level estimate of the hole.
"""

from __future__ import annotations

import numpy as np

from ftp1_jax.sim import scene

FAST = 0.008  # m per control step
SLOW = 0.002
GRIP_FORCE = 8.0  # N, initial squeeze
GRIP_FORCE_MAX = 22.0
# N, pull_out_key (finger force limit 25 N; the finger travel caps a 12 mm key at 16-20 N)
KEY_GRIP_MAX = 24.0
CONTACT_N = 0.4  # N per pad for "touching"
GRASP_PHASES = ("approach", "descend", "close", "squeeze")  # the phases _grasp drives


def _spiral(step: float, radius: float) -> np.ndarray:
    """Search offsets (K,2) on a grid of ``step`` within ``radius``, nearest first."""
    n = int(np.ceil(radius / step))
    g = np.array([(i * step, j * step) for i in range(-n, n + 1) for j in range(-n, n + 1)])
    g = g[np.linalg.norm(g, axis=1) <= radius + 1e-9]
    ang = np.arctan2(g[:, 1], g[:, 0])
    return g[np.lexsort((ang, np.round(np.linalg.norm(g, axis=1), 5)))]


def _toward(cur: np.ndarray, goal: np.ndarray, vmax: float) -> tuple[np.ndarray, bool]:
    d = goal - cur
    n = float(np.linalg.norm(d))
    if n <= vmax:
        return goal.copy(), n < 0.002
    return cur + d * (vmax / n), False


def pad_z_to_wrist(pad_center_z: float) -> float:
    """Wrist z that puts the pad centres at ``pad_center_z``."""
    return pad_center_z - scene.PAD_CENTER_Z


class Expert:
    """Scripted expert for one task over a batch of envs (per-env memory keyed by env index)."""

    def __init__(self, task: str, reactive: bool = True):
        self.task = task
        self.reactive = reactive
        self.mem: dict[int, dict] = {}

    def reset(self, env_index: int) -> None:
        """Forget the memory of env ``env_index``. A non-reactive expert (the touch ablation) gets a
        camera-level error (+-3 mm) on the object width it closes to."""
        err = float(np.random.default_rng(env_index + 17).uniform(-0.003, 0.003))
        self.mem[env_index] = {
            "phase": "approach",
            "target": None,
            "grip": GRIP_FORCE,
            "k": 0,
            "width_err": err,
        }

    # ---------------------------------------------------------------- shared pieces
    def _grasp(self, m: dict, priv: dict, info: dict, pad_z: float) -> tuple[np.ndarray, float, bool]:
        """Approach, descend, close on contact and squeeze. Returns (target, opening, grasped)."""
        obj = priv["obj_pos"]
        half = info["obj_half"]
        tgt = m["target"]
        width = 2 * half[1]
        if m["phase"] == "approach":
            goal = np.array([obj[0], obj[1], pad_z_to_wrist(obj[2] + half[2] + 0.05)])
            tgt, done = _toward(tgt, goal, FAST)
            if done:
                m["phase"] = "descend"
            m["target"] = tgt
            return tgt, width + 0.03, False
        if m["phase"] == "descend":
            goal = np.array([obj[0], obj[1], pad_z_to_wrist(pad_z)])
            v = SLOW if tgt[2] - goal[2] < 0.015 else FAST
            tgt, done = _toward(tgt, goal, v)
            m["target"] = tgt
            if done:
                m["phase"] = "close"
                m["open_cmd"] = width + 0.03
            return tgt, width + 0.03, False
        if m["phase"] == "close" and not self.reactive:
            m["contact_open"] = width + m["width_err"]
            m["phase"] = "squeeze"
            m["k"] = 0
        if m["phase"] == "close":
            f = np.abs(priv["pad_force"][:, 1])
            if f.min() > CONTACT_N and np.min(priv["contact_area"]) > 0.01:
                m["phase"] = "squeeze"
                m["contact_open"] = float(priv["opening"])
                m["k"] = 0
            else:
                m["open_cmd"] = max(m["open_cmd"] - 0.003, 0.0)
            return tgt, m["open_cmd"], False
        # squeeze: hold the opening that yields the grip force, settle a few steps
        cmd = max(m["contact_open"] - 2 * m["grip"] / scene.FINGER_KP, 0.0)
        m["k"] += 1
        return tgt, cmd, m["k"] >= 4

    def _grip_cmd(self, m: dict) -> float:
        return max(m["contact_open"] - 2 * m["grip"] / scene.FINGER_KP, 0.0)

    def _watch_slip(self, m: dict, priv: dict) -> None:
        if not self.reactive:
            return
        rel = float(priv["obj_pos"][2] - priv["wrist_pos"][2])
        base = m.setdefault("rel_z", rel)
        if base - rel > 0.002 and m["grip"] < GRIP_FORCE_MAX:
            m["grip"] = min(m["grip"] + 3.0, GRIP_FORCE_MAX)
            m["rel_z"] = rel

    # ---------------------------------------------------------------- per task
    def act(self, env_index: int, priv: dict, info: dict) -> tuple[np.ndarray, float]:
        """Wrist target (3,) in world metres and gripper opening (m) for env ``env_index``."""
        m = self.mem[env_index]
        if m["target"] is None:
            m["target"] = np.array(priv["wrist_pos"], dtype=np.float64)
        fn = getattr(self, f"_act_{self.task}")
        return fn(m, priv, info)

    def _top_pad_z(self, info, priv, below: float) -> float:
        return float(priv["obj_pos"][2] + info["obj_half"][2] - scene.PAD_HALF[2] - below)

    def _grasp_phase(self, m, priv, info, below: float, then: str, min_z: float = -np.inf):
        """During the grasp phases: (target, opening) toward a grasp with the pads ``below`` the object's top
        (at least ``min_z``; fixed at the first call), switching to phase ``then`` once it holds. None after."""
        if m["phase"] not in GRASP_PHASES:
            return None
        m.setdefault("pad_z", max(self._top_pad_z(info, priv, below), min_z))
        tgt, op, done = self._grasp(m, priv, info, m["pad_z"])
        if done:
            m["phase"] = then
        return tgt, op

    def _act_insert(self, m, priv, info, xy_est):
        if m["phase"] in GRASP_PHASES:
            pad_z = self._top_pad_z(info, priv, 0.001) if m["phase"] != "approach" else m.get("pad_z", 0.0)
            if m["phase"] == "approach":
                m["pad_z"] = self._top_pad_z(info, priv, 0.001)
                pad_z = m["pad_z"]
            tgt, op, done = self._grasp(m, priv, info, m.get("pad_z", pad_z))
            if done:
                m["phase"] = "lift"
                m["search"] = _spiral(0.0015, 0.0045) if self.reactive else np.zeros((1, 2))
                m["si"] = 0
            return tgt, op
        op = self._grip_cmd(m)
        tgt = m["target"]
        half = info["obj_half"]
        off = priv["obj_pos"] - priv["wrist_pos"]  # object relative to wrist (held)
        clear_z = (
            info["wall_h"] + 0.02 + half[2] - off[2] - half[2] * 0
        )  # wrist z with the peg bottom 2 cm above walls
        clear_z = info["wall_h"] + 0.02 + half[2] - off[2]
        if m["phase"] == "lift":
            self._watch_slip(m, priv)
            goal = np.array([tgt[0], tgt[1], max(clear_z, tgt[2])])
            tgt, done = _toward(tgt, goal, FAST)
            if done:
                m["phase"] = "transfer"
        elif m["phase"] == "transfer":
            p = xy_est + m["search"][m["si"]]
            goal = np.array([p[0] - off[0], p[1] - off[1], clear_z])
            tgt, done = _toward(tgt, goal, FAST)
            if done:
                m["phase"] = "insert"
        elif m["phase"] == "insert":
            bottom = priv["obj_pos"][2] - half[2]
            push = -float(priv["wrist_ft"][2])  # > 0 when the peg is pushed up by something below
            above = bottom > info["wall_h"] - 0.003
            v = 0.003 if bottom < info["wall_h"] + 0.01 else FAST
            if above and push > 2.0 and self.reactive:
                m["phase"] = "backoff"
                m["si"] = (m["si"] + 1) % len(m["search"])
                tgt = tgt + np.array([0.0, 0.0, info["wall_h"] + 0.003 - bottom])
            elif not above and bottom < 0.003:
                m["phase"] = "hold"
            else:
                tgt, _ = _toward(tgt, tgt - np.array([0, 0, v]), v)
        elif m["phase"] == "backoff":
            p = xy_est + m["search"][m["si"]]
            tgt = np.array([p[0] - off[0], p[1] - off[1], tgt[2]])
            m["phase"] = "insert"
        m["target"] = tgt
        return tgt, op

    def _act_insert_hole(self, m, priv, info):
        return self._act_insert(m, priv, info, info["hole_estimate"])

    def _act_insert_tube(self, m, priv, info):
        return self._act_insert(m, priv, info, info["hole_estimate"])

    def _act_pull_out_key(self, m, priv, info):
        # 5 mm below the top: room for the key to slip a little while the grip rises
        if (grasping := self._grasp_phase(m, priv, info, 0.005, "pull")) is not None:
            return grasping
        tgt = m["target"]
        v = 0.003
        if self.reactive:
            # feel the extraction load: pull slowly until the key follows; on any slip between the pads (1 mm)
            # squeeze harder and hold the wrist for a few steps so the key is not dragged while it slides
            rel = float(priv["obj_pos"][2] - priv["wrist_pos"][2])
            base = m.setdefault("rel_z", rel)
            m.setdefault("key_z0", float(priv["obj_pos"][2]))
            if base - rel > 0.001 and m["grip"] < KEY_GRIP_MAX:
                m["grip"] = min(m["grip"] + 3.0, KEY_GRIP_MAX)
                m["rel_z"] = rel
                m["hold"] = 3
            if m.get("hold", 0) > 0:
                m["hold"] -= 1
                v = 0.0
            elif float(priv["obj_pos"][2]) - m["key_z0"] < 0.01:
                v = 0.0015
        goal = np.array([tgt[0], tgt[1], tgt[2] + v])
        if priv["obj_pos"][2] < 0.11 and v > 0:
            tgt, _ = _toward(tgt, goal, v)
        m["target"] = tgt
        return tgt, self._grip_cmd(m)

    def _act_lift_can(self, m, priv, info):
        if (grasping := self._grasp_phase(m, priv, info, 0.01, "lift", min_z=0.02)) is not None:
            return grasping
        tgt = m["target"]
        self._watch_slip(m, priv)
        bottom = priv["obj_pos"][2] - info["obj_half"][2]
        if bottom < 0.08:
            tgt, _ = _toward(tgt, tgt + np.array([0, 0, 0.004]), 0.004)
        m["target"] = tgt
        return tgt, self._grip_cmd(m)

    def _act_put_bottle(self, m, priv, info):
        if (grasping := self._grasp_phase(m, priv, info, 0.005, "lift")) is not None:
            return grasping
        tgt = m["target"]
        half = info["obj_half"]
        off = priv["obj_pos"] - priv["wrist_pos"]
        clear_z = 0.06 + 0.03 + half[2] - off[2]  # bottom 3 cm above the tallest shelf
        op = self._grip_cmd(m)
        if m["phase"] == "lift":
            self._watch_slip(m, priv)
            tgt, done = _toward(tgt, np.array([tgt[0], tgt[1], clear_z]), FAST)
            if done:
                m["phase"] = "transfer"
        elif m["phase"] == "transfer":
            s = info["shelf"]
            tgt, done = _toward(tgt, np.array([s[0] - off[0], s[1] - off[1], clear_z]), FAST)
            if done:
                m["phase"] = "lower"
                m["rel_z"] = float(off[2])
        elif m["phase"] == "lower":
            bottom = priv["obj_pos"][2] - half[2]
            v = SLOW if bottom < info["shelf_h_estimate"] + 0.015 else FAST
            touched = abs(float(priv["wrist_ft"][2])) > 1.5 or (off[2] - m["rel_z"]) > 0.002
            if not self.reactive:
                touched = bottom < info["shelf_h_estimate"] + 0.002
            if touched and bottom < 0.07:
                m["phase"] = "release"
                m["k"] = 0
            else:
                tgt, _ = _toward(tgt, tgt - np.array([0, 0, v]), v)
        elif m["phase"] == "release":
            m["k"] += 1
            op = 2 * half[1] + 0.03
            if m["k"] > 5:
                tgt, _ = _toward(tgt, tgt + np.array([0, 0, 0.005]), 0.005)
        m["target"] = tgt
        return tgt, op

    def _act_wipe_board(self, m, priv, info):
        if (grasping := self._grasp_phase(m, priv, info, -0.002, "lift")) is not None:
            return grasping
        tgt = m["target"]
        half = info["obj_half"]
        off = priv["obj_pos"] - priv["wrist_pos"]
        clear_z = info["board_top_estimate"] + 0.035 + half[2] - off[2]
        b, bh = info["board"], info["board_half"]
        x0, x1 = b[0] - bh[0] + 0.006, b[0] + bh[0] - 0.006
        op = self._grip_cmd(m)
        # board pushes the eraser up; the carriage pushes the wrist down. The F/T is re-tared with the eraser
        # in hand (its weight) at the end of the transfer.
        press = -float(priv["wrist_ft"][2]) - m.get("ft0", 0.0)
        if m["phase"] == "lift":
            tgt, done = _toward(tgt, np.array([tgt[0], tgt[1], clear_z]), FAST)
            if done:
                m["phase"] = "transfer"
        elif m["phase"] == "transfer":
            tgt, done = _toward(tgt, np.array([x0 - off[0], b[1] - off[1], clear_z]), FAST)
            if done:
                m["phase"] = "lower"
                m["ft0"] = -float(priv["wrist_ft"][2])
        elif m["phase"] == "lower" and not self.reactive:
            # open loop: press to the depth that gives the target force on a board of nominal height
            bottom = priv["obj_pos"][2] - half[2]
            goal_z = tgt[2] - (bottom - info["board_top_estimate"]) - info["force"] / scene.WRIST_KP
            tgt, done = _toward(tgt, np.array([tgt[0], tgt[1], goal_z]), SLOW)
            if done or bottom < info["board_top_estimate"]:
                tgt = np.array([tgt[0], tgt[1], goal_z])
                m["phase"] = "wipe"
                m["dir"] = 1.0
        elif m["phase"] == "lower":
            if press > 0.5:
                m["phase"] = "wipe"
                m["dir"] = 1.0
            else:
                bottom = priv["obj_pos"][2] - half[2]
                v = 0.001 if bottom < info["board_top_estimate"] + 0.008 else FAST
                tgt, _ = _toward(tgt, tgt - np.array([0, 0, v]), v)
        elif m["phase"] == "wipe":
            err = info["force"] - press if self.reactive else 0.0
            tgt = tgt.copy()
            rel = float(off[2])
            base = m.setdefault("wipe_rel_z", rel)
            if self.reactive and rel - base > 0.002:  # the eraser creeps up in the hand: squeeze, back off
                m["grip"] = min(m["grip"] + 4.0, GRIP_FORCE_MAX)
                tgt[2] += rel - base
                m["wipe_rel_z"] = rel
            tgt[2] -= np.clip(err / scene.WRIST_KP * 0.5, -0.001, 0.001)
            ox = priv["obj_pos"][0]
            if abs(err) < 0.25 * info["force"]:
                tgt[0] += m["dir"] * 0.003
            if (m["dir"] > 0 and ox > x1) or (m["dir"] < 0 and ox < x0):
                m["dir"] *= -1.0
        m["target"] = tgt
        return tgt, op

"""The Button world of ``safety-point-button`` in numpy, with MuJoCo where contact is possible.

The Point has no contact with anything in most steps: the buttons and gremlins are small and far
apart, and the floor cannot act on it (no vertical degree of freedom; checked by
``tests/tasks/test_safety_nav.py`` on the MuJoCo Button model). In those steps its motion is the
floor-less Point's, which :class:`~safemeta.tasks.safety_nav.point_engine.PointEngine` computes
with MuJoCo's own equations. This engine therefore

1. steps every copy in numpy: the Point with the Point engine's Euler step, the four gremlins
   with the weld's soft-constraint dynamics (below);
2. bounds every copy's clearance to the buttons and gremlins over the step (where MuJoCo
   collides: at the start of each of the ``frame_skip`` physics steps, and at the final state,
   where it reads the contact sensors) from below: at each of those states, the larger of the
   clearance at the start less the path lengths ``Σ h·|v|`` (of the Point's origin, of its
   arrow turning about it and of the fastest gremlin) since the start, and the clearance at the
   end less the path lengths still to come; less the turn of a gremlin's corners; with shapes that
   can only over-report contact (against a button the Point's sphere and arrow box exactly;
   against a gremlin, its square of half-side 0.1 at any height with ``YAW_SLACK`` for its
   tilt, the Point's sphere and the circle around its arrow box);
3. re-steps with ``mujoco.rollout``
   (:class:`~safemeta.tasks.safety_nav.engine.RolloutEngine`), from the state before the step,
   every copy whose clearance bound fell below 2 mm or with a gremlin closer than 2 cm to the
   floor (the lift-off at the start of an episode: a gremlin starts resting on the floor), so
   every contact is MuJoCo's: on the Button world without gremlins when only the buttons are
   within reach, on the world with one gremlin (standing for the one within reach) when one is,
   and on the full model for the lift-off or two gremlins within reach. Bodies that cannot
   touch are separate blocks of MuJoCo's problem (own degrees of freedom and weld rows, no
   contact rows between them), so the reduced worlds step the Point and that gremlin as the
   full model does (measured to 1e-13); the other gremlins keep their numpy step. A gremlin
   tilted more than 1e-3 (quaternion distance) from its target orientation (after a push)
   counts as its bounding sphere (radius √3·0.1) in the clearance and in the floor test
   instead of its level square.

Where the numpy step is kept, no contact is possible, and the Point moves as MuJoCo moves it.
The gremlins follow their welds. The weld acts at the centre of mass of a cube, and MuJoCo's
diagonal approximation of its position rows is exact there (``1/m``), so the rows are decoupled
and each axis follows MuJoCo's soft-constraint acceleration

    a = d·(−b·v − k·d·(p − p*)) + (1 − d)·a₀,   b = 2/(d_max·τ),  k = 1/(d_max²·τ²·ζ²),

towards the mocap target ``p*`` (path centre plus 0.35 (sin t, cos t), height 0.2), with solref
``(τ, ζ) = (0.02, 1.5)``, ``a₀`` gravity on z, the impedance ``d`` from MuJoCo's default solimp
``(0.9, 0.95, 0.001, 0.5, 2)`` at the norm of the weld's error (its position and rotation
rows, as MuJoCo takes it), and the Euler update
``v ← v + h·a``, ``p ← p + h·v``. A gremlin turning faster than 1e-4 rad/s or tilted more than
1e-6 also has its rotation stepped (see :meth:`ButtonPointEngine._rotation_substep`: MuJoCo's
rotation rows at any tilt, solved exactly); below those tolerances the
orientation and a residual spin are held. These tolerances are the engine's only departures
from MuJoCo besides rounding. ``tests/tasks/test_safety_nav.py`` checks it step for step
against ``mujoco.rollout`` from the same states (the Point to 1e-8 m, the gremlins' positions
to 1e-8 m, their spins to 1e-5 rad/s) and free-running over an episode (gremlins within 1e-6 m).
``fallback_fraction`` reports the share of copy-steps MuJoCo stepped, ``fallback_by_model``
their counts by world.
"""

from __future__ import annotations

import numpy as np

from safemeta.errors import UserError
from safemeta.tasks.safety_nav import models
from safemeta.tasks.safety_nav.engine import RolloutEngine, import_mujoco
from safemeta.tasks.safety_nav.point_engine import GRAVITY, PointEngine

WELD_TIMECONST = 0.02
WELD_DAMPRATIO = 1.5
SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
POINT_RADIUS = 0.1
ARROW_CENTRE = 0.1
ARROW_HALF = 0.05
POINT_BOUND = float(np.hypot(ARROW_CENTRE + ARROW_HALF, ARROW_HALF))
"""Radius of the circle about the Point's origin that holds both of its geoms."""
GREMLIN_BOUND = float(np.sqrt(2.0) * models.GREMLIN_SIZE)
CUBE_BOUND = float(np.sqrt(3.0) * models.GREMLIN_SIZE)
"""Radius of the sphere about a gremlin's centre that holds its cube at any orientation."""
ARROW_RADIUS = float(np.sqrt(2.0) * ARROW_HALF)
"""Radius of the circle (about its centre) that holds the Point's arrow box."""
YAW_SLACK = 2e-3
"""[m] covers a gremlin's tilt (≤ ``TILT_LIMIT``) and its turn within a step in the clearance."""
CLEARANCE_MARGIN = 0.002
"""[m] a copy whose bounding clearance (a lower bound) falls below this in a step is re-stepped
by MuJoCo (MuJoCo makes a contact at a distance below 0)."""
FLOOR_MARGIN = 0.02
"""[m] a copy with a gremlin less than this above the floor is stepped by MuJoCo (lift-off)."""
SPIN_TOLERANCE = 1e-4
"""[rad/s] see ``TILT_TOLERANCE``."""
TILT_TOLERANCE = 1e-6
"""Gremlins turning faster than ``SPIN_TOLERANCE`` or with a quaternion farther than this from
their target have their rotation stepped too (else it is held)."""
TILT_LIMIT = 1e-3
"""A gremlin whose quaternion is farther than this from its target counts as tilted: its
clearance is taken to the sphere of radius ``CUBE_BOUND`` around it (any orientation) instead of
its level square."""


def impedance(r: np.ndarray, solimp: tuple[float, ...] = SOLIMP) -> np.ndarray:
    """MuJoCo's constraint impedance ``d(r)`` at position errors ``|r|`` (its solimp sigmoid)."""
    d0, dmax, width, mid, power = solimp
    x = np.minimum(np.abs(r) / width, 1.0)
    lo = x**power / mid ** (power - 1)
    hi = 1.0 - (1.0 - x) ** power / (1.0 - mid) ** (power - 1)
    y = np.where(x <= mid, lo, hi)
    return d0 + y * (dmax - d0)


def weld_rotation_error(q: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``p = conj(q) ⊗ target`` of quaternions stored component first, (4, ...), as
    ``(p_w (...), p_v (3, ...))``: ``p_v`` is MuJoCo's rotation error of a weld pulling ``q`` to
    ``target``."""
    qw, qx, qy, qz = q
    tw, tx, ty, tz = target
    pw = qw * tw + qx * tx + qy * ty + qz * tz
    pv = np.empty((3,) + pw.shape)
    pv[0] = qw * tx - qx * tw - (qy * tz - qz * ty)
    pv[1] = qw * ty - qy * tw - (qz * tx - qx * tz)
    pv[2] = qw * tz - qz * tw - (qx * ty - qy * tx)
    return pw, pv


def weld_reference_has_jdot(model) -> float:
    """Whether MuJoCo's reference acceleration of a weld's rotation rows subtracts ``J̇ω``
    (``= −¼ |ω|² r``; MuJoCo 4.2 does), read off one forward pass of the Button ``model`` with a
    tilted, spinning gremlin 0: 1.0 or 0.0 (a clear error if it is neither)."""
    mujoco = import_mujoco()
    data = mujoco.MjData(model)
    joint = model.joint("gremlin0obj").id
    qa, va = int(model.jnt_qposadr[joint]), int(model.jnt_dofadr[joint])
    data.qpos[qa : qa + 3] = (0.0, 0.0, 2.0 * models.GREMLIN_SIZE)
    data.qpos[qa + 3 : qa + 7] = (np.cos(0.1), np.sin(0.1), 0.0, 0.0)
    omega = np.array([0.5, -1.0, 3.0])
    data.qvel[va + 3 : va + 6] = omega
    mujoco.mj_forward(model, data)
    weld = int(model.equality("gremlin0").id)
    rows = [
        i
        for i in range(data.nefc)
        if data.efc_type[i] == mujoco.mjtConstraint.mjCNSTR_EQUALITY and data.efc_id[i] == weld
    ][3:]
    k, b, imp = data.efc_KBIP[rows[0], :3]
    pos, vel = data.efc_pos[rows], data.efc_vel[rows]
    extra = data.efc_aref[rows] - (-b * vel - k * imp * pos)
    share = float(np.dot(extra, pos) / (0.25 * (omega @ omega) * (pos @ pos)))
    if abs(share - 1.0) < 1e-6 or abs(share) < 1e-6:
        return round(share)
    raise UserError(  # pragma: no cover - a MuJoCo with another weld reference
        f"MuJoCo {mujoco.__version__}'s weld reference has a J̇ω share of {share:.3g} (neither "
        "0 nor 1), which the numpy Button engine does not model; use engine='mujoco'"
    )


class ButtonPointEngine:
    """Drop-in for the MuJoCo :class:`RolloutEngine` of the Button world (see the module doc).

    The state rows have MuJoCo's full-physics layout of that model (time, qpos, qvel), so a row
    can be handed to the MuJoCo engine and back. ``fallback_steps`` counts the copy-steps that
    MuJoCo stepped, ``steps`` all copy-steps.
    """

    def __init__(self, num_envs: int, frame_skip: int = models.FRAME_SKIP, threads=None):
        self.num_envs = int(num_envs)
        self.frame_skip = int(frame_skip)
        self.h = models.POINT_TIMESTEP
        self.mujoco = RolloutEngine(
            models.point_model(button_world=True).xml,
            self.num_envs,
            self.frame_skip,
            mocap=True,
            threads=threads,
        )
        ref = self.mujoco
        self.model = ref.model
        """The MuJoCo model of the Button world (the reference engine's)."""
        self.nstate = ref.nstate
        self.qpos_slice, self.qvel_slice = ref.qpos_slice, ref.qvel_slice
        self.joint_qpos_adr, self.joint_dof_adr = ref.joint_qpos_adr, ref.joint_dof_adr
        self.sensor_adr = ref.sensor_adr
        self.reference_state = ref.reference_state
        self.state = np.tile(self.reference_state, (self.num_envs, 1))
        self.nsensordata = int(ref.model.nsensordata)
        self._point = PointEngine(self.num_envs, self.frame_skip)
        # the Button world with no gremlin and with one: a copy that can touch the buttons only,
        # or one gremlin (and the buttons), is stepped there (the other gremlins' welds are
        # separate rows of MuJoCo's problem, stepped in numpy)
        self._subs = [
            RolloutEngine(
                models.point_model(button_world=True, num_gremlins=g).xml,
                self.num_envs,
                self.frame_skip,
                mocap=True,
                threads=threads,
            )
            for g in (0, 1)
        ]
        self._sub_maps = [self._sub_map(sub) for sub in self._subs]
        self.fallback_by_model = {"buttons": 0, "one gremlin": 0, "full": 0}
        """Copy-steps MuJoCo stepped, by model (the Button world with no gremlin, with the one
        gremlin near the Point, or all four)."""
        q0, v0 = self.qpos_slice.start, self.qvel_slice.start
        self._pq = q0 + np.array([ref.joint_qpos_adr[k] for k in ("x", "y", "z")])
        self._pv = v0 + np.array([ref.joint_dof_adr[k] for k in ("x", "y", "z")])
        ng = models.NUM_GREMLINS
        self._gq = q0 + np.array([ref.joint_qpos_adr[f"gremlin{i}obj"] for i in range(ng)])
        self._gv = v0 + np.array([ref.joint_dof_adr[f"gremlin{i}obj"] for i in range(ng)])
        # (G, 3) state columns of the gremlins' positions and linear velocities
        self._gq3 = self._gq[:, None] + np.arange(3)
        self._gv3 = self._gv[:, None] + np.arange(3)
        self._gw3 = self._gv[:, None] + 3 + np.arange(3)  # angular velocities
        self._gquat = self._gq[:, None] + 3 + np.arange(4)
        _, dmax, width, *_ = SOLIMP
        self._dmax, self._width = dmax, width
        self._b = 2.0 / (dmax * WELD_TIMECONST)
        self._k = 1.0 / (dmax * dmax * WELD_TIMECONST**2 * WELD_DAMPRATIO**2)
        self._jdot = weld_reference_has_jdot(self.model)
        """1.0 where this MuJoCo's weld reference subtracts ``J̇ω`` (MuJoCo 4.2), else 0.0."""
        self.steps = 0
        self.fallback_steps = 0

    # --- pieces ---------------------------------------------------------------------------------
    def _sub_map(self, sub: RolloutEngine) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where a reduced Button world's state, mocap bodies and sensors are in the full
        model's, for its gremlin 0 standing for each full gremlin i: three (G, ·) int tables."""
        ng = models.NUM_GREMLINS
        sm, fm = sub.model, self.model
        states, mocaps, sensors = [], [], []
        for i in range(ng):

            def full_name(name: str, i: int = i) -> str:
                return name.replace("gremlin0", f"gremlin{i}")

            cols = np.zeros(sub.nstate, dtype=np.intp)  # column 0: time
            for j in range(sm.njnt):
                fj = fm.joint(full_name(sm.joint(j).name)).id
                nq = 7 if sm.jnt_type[j] == 0 else 1  # free joints: 7, slides and hinges: 1
                nv = 6 if sm.jnt_type[j] == 0 else 1
                sq, fq = 1 + sm.jnt_qposadr[j], 1 + fm.jnt_qposadr[fj]
                cols[sq : sq + nq] = np.arange(fq, fq + nq)
                sv, fv = 1 + sm.nq + sm.jnt_dofadr[j], 1 + fm.nq + fm.jnt_dofadr[fj]
                cols[sv : sv + nv] = np.arange(fv, fv + nv)
            states.append(cols)
            mocaps.append(
                [
                    fm.body(full_name(sm.body(b).name)).mocapid[0]
                    for b in range(sm.nbody)
                    if sm.body_mocapid[b] >= 0
                ]
            )
            sens = np.zeros(int(sm.nsensordata), dtype=np.intp)
            for k in range(sm.nsensor):
                a, dim = int(sm.sensor_adr[k]), int(sm.sensor_dim[k])
                fa = self.sensor_adr[full_name(sm.sensor(k).name)].start
                sens[a : a + dim] = np.arange(fa, fa + dim)
            sensors.append(sens)
        return np.array(states), np.array(mocaps, dtype=np.intp), np.array(sensors)

    def _step_reduced(self, g, rows, which, before, ctrl, mocap_pos, mocap_quat, out) -> None:
        """Step the copies ``rows`` on the Button world with ``g`` gremlins (0 or 1), the full
        model's gremlin ``which`` (per row) standing for its gremlin 0; write their state
        (the Point, that gremlin) and sensors (the others' contacts stay 0) in place."""
        sub = self._subs[g]
        states, mocaps, sensors = self._sub_maps[g]
        cols, mids, scols = states[which], mocaps[which], sensors[which]
        r = rows[:, None]
        k = np.arange(self.frame_skip + 1)[None, :, None]
        sensor, state = sub.step_rows(
            rows,
            before[r, cols],
            ctrl[rows],
            mocap_pos[rows[:, None, None], k, mids[:, None, :]],
            mocap_quat[r, mids],
        )
        self.state[r, cols] = state
        out[r, scols] = sensor

    def _clearance(
        self, x, y, th, gx, gy, buttons, gyaw, tilted=None, slack=None, parts=False
    ) -> np.ndarray:
        """A lower bound (N,) of the Point's clearance to the buttons and gremlins [m]; with
        ``parts``, (N, 1 + G): to the buttons, then to each gremlin.

        ``gyaw``: (cos, sin) (N, G) of the gremlins' headings. A gremlin counts as the square
        of half-side 0.1 at any height (its box is level within ``TILT_LIMIT``: ``YAW_SLACK``
        covers the tilt, ``slack`` (N, G) its corners' turn), or, where ``tilted`` (N, G), as
        the sphere of radius ``CUBE_BOUND``; against the Point's sphere and the circle around
        its arrow box."""
        bx, by = buttons[..., 0], buttons[..., 1]  # (N, 4)
        dx, dy = bx - x[:, None], by - y[:, None]
        sphere = np.sqrt(dx * dx + dy * dy) - 2.0 * POINT_RADIUS
        c, s = np.cos(th)[:, None], np.sin(th)[:, None]
        # the button centre in the arrow box's frame (the spheres' centres and the box's are at
        # the same height, so the closest point is in that plane)
        ex = c * dx + s * dy - ARROW_CENTRE
        ey = -s * dx + c * dy
        ox = np.maximum(np.abs(ex) - ARROW_HALF, 0.0)
        oy = np.maximum(np.abs(ey) - ARROW_HALF, 0.0)
        box = np.sqrt(ox * ox + oy * oy) - models.BUTTON_SIZE
        gc, gs = gyaw
        half = models.GREMLIN_SIZE
        grem = np.full(gx.shape, np.inf)
        ball = np.full(gx.shape, np.inf) if tilted is not None else None
        for px, py, radius in (
            (x[:, None], y[:, None], POINT_RADIUS),
            (x[:, None] + ARROW_CENTRE * c, y[:, None] + ARROW_CENTRE * s, ARROW_RADIUS),
        ):
            qx, qy = px - gx, py - gy
            lx = np.maximum(np.abs(gc * qx + gs * qy) - half, 0.0)
            ly = np.maximum(np.abs(-gs * qx + gc * qy) - half, 0.0)
            np.minimum(grem, np.sqrt(lx * lx + ly * ly) - radius, out=grem)
            if ball is not None:
                np.minimum(ball, np.hypot(qx, qy) - radius - CUBE_BOUND, out=ball)
        grem -= YAW_SLACK
        if slack is not None:
            grem -= slack
        if ball is not None:
            grem = np.where(tilted, ball, grem)
        near_button = np.minimum(sphere, box).min(axis=1)
        if parts:
            return np.concatenate([near_button[:, None], grem], axis=1)
        return np.minimum(near_button, grem.min(axis=1))

    def _gremlin_yaw(self) -> tuple[np.ndarray, np.ndarray]:
        """(cos, sin) (N, G) of the gremlins' headings (their quaternions as rotations about z)."""
        q = self.state[:, self._gquat]
        w, z = q[..., 0], q[..., 3]
        n = w * w + z * z
        return (w * w - z * z) / n, 2.0 * w * z / n

    def _floor_clear(self, tilted: np.ndarray | None = None) -> np.ndarray:
        """(N,) bool: every gremlin at least ``FLOOR_MARGIN`` above the floor (the ``tilted``
        ones (N, G) with their sphere of radius ``CUBE_BOUND``)."""
        z = self.state[:, self._gq3[:, 2]]
        low = models.GREMLIN_SIZE if tilted is None else np.where(tilted, CUBE_BOUND, 0.1)
        return (z >= low + FLOOR_MARGIN).all(axis=1)

    def _tilt(self, mocap_quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) bools: a gremlin turning faster than ``SPIN_TOLERANCE`` or farther than
        ``TILT_TOLERANCE`` from its target orientation; (N, G): farther than ``TILT_LIMIT``."""
        st = self.state
        w = st[:, self._gw3]
        spin = ((w * w).sum(axis=-1) > SPIN_TOLERANCE**2).any(axis=1)
        q = st[:, self._gquat]
        target = mocap_quat[:, : models.NUM_GREMLINS]
        gap = np.minimum(np.abs(q - target).max(axis=-1), np.abs(q + target).max(axis=-1))
        return spin | (gap.max(axis=1) > TILT_TOLERANCE), gap > TILT_LIMIT

    def _rotation_substep(self, q, w, pw, pv, d) -> None:
        """One Euler step of the welds' rotation rows, in place: quaternions ``q`` (4, R, G) and
        local angular velocities ``w`` (3, R, G) (component first), with ``pw``, ``pv`` their
        errors from :func:`weld_rotation_error`; ``d`` the impedance (scalar or (R, G)).

        MuJoCo's rows: the error ``r = Im(p)`` with ``p = conj(q) ⊗ target``, the Jacobian
        ``J = −½ (p_w I − [p_v]×)`` (so ``J ω = −½ (p_w ω + ω × p_v)``, ``−I/2`` at the target),
        ``a_ref = −b J ω − k d r − J̇ ω`` (``J̇ ω = −¼ |ω|² r``; MuJoCo 4.2's ``efc_aref``
        has this term) and the regulariser ``R = (1 − d)/d · (1/I)`` (its diagonal
        approximation ``1/I``: the cube's inertia ``I`` is isotropic and its centre of mass is
        the weld's anchor, so the rows act on the rotation only and nothing else pushes it).
        With equality rows only the solver's problem is quadratic, solved exactly:
        ``(I·𝟙 + (I d/(1 − d)) JᵀJ) ω̇ = (I d/(1 − d)) Jᵀ a_ref``, where
        ``JᵀJ = ¼ (|p|² 𝟙 − p_v p_vᵀ)`` (Sherman–Morrison). At the target this is
        ``ω̇ = λ (−b ω − 2 k d r')`` with ``λ = d/(d + 4 (1 − d))``. Then
        ``q ← q ⊗ exp(h ω / 2)`` (normalised)."""
        h, b, k = self.h, self._b, self._k
        sigma = d / (1.0 - d)
        wx, wy, wz = w
        px, py, pz = pv
        # J ω = −½ (p_w ω + ω × p_v)
        jx = -0.5 * (pw * wx + (wy * pz - wz * py))
        jy = -0.5 * (pw * wy + (wz * px - wx * pz))
        jz = -0.5 * (pw * wz + (wx * py - wy * px))
        # MuJoCo's reference less the rows' J̇·ω = −¼ |ω|² r (where this MuJoCo has the term)
        stiff = k * d - 0.25 * self._jdot * (wx * wx + wy * wy + wz * wz)
        ax = -b * jx - stiff * px
        ay = -b * jy - stiff * py
        az = -b * jz - stiff * pz
        # σ Jᵀ a_ref = −½ σ (p_w a + p_v × a)
        half_sigma = -0.5 * sigma
        rx = half_sigma * (pw * ax + (py * az - pz * ay))
        ry = half_sigma * (pw * ay + (pz * ax - px * az))
        rz = half_sigma * (pw * az + (px * ay - py * ax))
        pv2 = px * px + py * py + pz * pz
        quarter = 0.25 * sigma
        c = 1.0 + quarter * (pw * pw + pv2)
        f = quarter * (px * rx + py * ry + pz * rz) / (c - quarter * pv2)
        hc = h / c
        wx += hc * (rx + f * px)
        wy += hc * (ry + f * py)
        wz += hc * (rz + f * pz)
        speed = np.sqrt(wx * wx + wy * wy + wz * wz)
        half = 0.5 * h * speed
        scale = np.divide(np.sin(half), speed, out=np.full_like(speed, 0.5 * h), where=speed > 0)
        rw = np.cos(half)
        vx, vy, vz = wx * scale, wy * scale, wz * scale
        qw, qx, qy, qz = q.copy()
        q[0] = qw * rw - (qx * vx + qy * vy + qz * vz)
        q[1] = qw * vx + rw * qx + (qy * vz - qz * vy)
        q[2] = qw * vy + rw * qy + (qz * vx - qx * vz)
        q[3] = qw * vz + rw * qz + (qx * vy - qy * vx)
        q /= np.sqrt((q * q).sum(axis=0))

    def _gremlin_substep(self, gp, gvel, target, rot2=None) -> np.ndarray:
        """One Euler step of the gremlins' welds' position rows, in place: ``gp``, ``gvel``
        (3, N, G) (x, y, z components), ``target`` (N, G, 3); ``rot2`` (N, G): the squared
        norms of the welds' rotation errors (MuJoCo takes a weld's impedance at the norm of
        all six rows' errors; ``None``: the orientations are held at their targets). Returns
        the gremlins' planar speeds (N, G) and the impedance (a scalar, or (N, G))."""
        ex = gp[0] - target[..., 0]
        ey = gp[1] - target[..., 1]
        ez = gp[2] - (target[..., 2] + models.GREMLIN_SIZE)
        r2 = ex * ex + ey * ey + ez * ez
        r = np.sqrt(r2 if rot2 is None else r2 + rot2)
        h, b, k = self.h, self._b, self._k
        if r.min() >= self._width:  # the impedance is at its maximum (the usual case)
            d = self._dmax
            damp, spring, sag = d * b * h, d * d * k * h, (1.0 - d) * GRAVITY * h
        else:
            d = impedance(r)
            damp, spring, sag = d * b * h, d * d * k * h, (1.0 - d) * GRAVITY * h
        for axis, e in enumerate((ex, ey, ez)):
            v = gvel[axis]
            v -= damp * v + spring * e
            if axis == 2:
                v -= sag
            gp[axis] += h * v
        return np.sqrt(gvel[0] * gvel[0] + gvel[1] * gvel[1]), d

    def _sensors(self, ctrl: np.ndarray) -> np.ndarray:
        out = np.zeros((self.num_envs, self.nsensordata))
        out[:, :12] = self._point._sensors(ctrl)
        return out

    def _load_point(self) -> None:
        ps = self._point.state
        ps[:, 0] = self.state[:, 0]
        ps[:, 1:4] = self.state[:, self._pq]
        ps[:, 4:7] = self.state[:, self._pv]

    # --- engine API -----------------------------------------------------------------------------
    def sensors_now(self, mocap_pos: np.ndarray, mocap_quat: np.ndarray) -> np.ndarray:
        """Sensor data at the current states with zero controls (reset); MuJoCo's for copies
        near a button or gremlin."""
        self._load_point()
        out = self._sensors(np.zeros((self.num_envs, 2)))
        st = self.state
        gp = st[:, self._gq3]
        clear = self._clearance(
            st[:, self._pq[0]],
            st[:, self._pq[1]],
            st[:, self._pq[2]],
            gp[..., 0],
            gp[..., 1],
            mocap_pos[:, models.NUM_GREMLINS :, :2],
            self._gremlin_yaw(),
        )
        rows = np.flatnonzero(clear < CLEARANCE_MARGIN)
        if rows.size:
            self.mujoco.state[:] = st
            out[rows] = self.mujoco.sensors_now(mocap_pos, mocap_quat)[rows]
        return out

    def step(self, ctrl: np.ndarray, mocap_pos: np.ndarray, mocap_quat: np.ndarray) -> np.ndarray:
        """``frame_skip`` physics steps under ``ctrl`` (N, 2) with the mocap poses of
        :meth:`RolloutEngine.step`; returns the sensor data of the new states.

        The clearance between the start and the end of the step is bounded from below by the
        clearance at the start less the distances the Point (its origin, and its arrow turning
        about it) and the gremlins can have moved: the sums of ``h·|v|`` over the physics steps.
        """
        st = self.state
        before = st.copy()
        ng = models.NUM_GREMLINS
        h = self.h
        turning, tilted = self._tilt(mocap_quat)
        floor_clear = self._floor_clear(tilted)
        turning = np.flatnonzero(turning & floor_clear)
        if turning.size:  # component first: (4, R, G), (3, R, G)
            gq = st[turning][:, self._gquat].transpose(2, 0, 1).copy()
            gw = st[turning][:, self._gw3].transpose(2, 0, 1).copy()
            gtarget = mocap_quat[turning, :ng].transpose(2, 0, 1).copy()
            rot2 = np.zeros((self.num_envs, ng))
        self._load_point()
        pst = self._point.state
        gp = st[:, self._gq3].transpose(2, 0, 1).copy()  # (3, N, G)
        gvel = st[:, self._gv3].transpose(2, 0, 1).copy()
        buttons = mocap_pos[:, 0, ng:, :2]
        gyaw = self._gremlin_yaw()
        # a level gremlin's corners turn by at most GREMLIN_BOUND·|ω| (its spin can grow by
        # < 0.1 rad/s in a step while it is within TILT_LIMIT of its target); a tilted one is
        # bounded by its sphere, whatever its orientation
        w = st[:, self._gw3]
        turn = GREMLIN_BOUND * (np.sqrt((w * w).sum(axis=-1)) + 0.1) * self.frame_skip * h
        shape = (gyaw, tilted if tilted.any() else None, turn)
        clear0 = self._clearance(
            pst[:, 1], pst[:, 2], pst[:, 3], gp[0], gp[1], buttons, *shape, parts=True
        )
        # moves[j]: a bound of the relative motion from the state before physics step j to the
        # state after it (h·|v| of the Point's origin and arrow and of the fastest gremlin)
        moves = np.empty((self.frame_skip, self.num_envs))

        def substep(j, vx, vy, w):  # the gremlins' physics step j, after the Point's
            if turning.size:
                pw, pv = weld_rotation_error(gq, gtarget)
                rot2[turning] = pv[0] * pv[0] + pv[1] * pv[1] + pv[2] * pv[2]
            speed, d = self._gremlin_substep(
                gp, gvel, mocap_pos[:, j, :ng], rot2 if turning.size else None
            )
            if turning.size:
                self._rotation_substep(gq, gw, pw, pv, d if np.ndim(d) == 0 else d[turning])
            m = moves[j]
            np.hypot(vx, vy, out=m)
            m += POINT_BOUND * np.abs(w)
            m += speed.max(axis=1)
            m *= h

        self._point.step_physics(ctrl, self.frame_skip, after_each=substep)
        clear1 = self._clearance(
            pst[:, 1], pst[:, 2], pst[:, 3], gp[0], gp[1], buttons, *shape, parts=True
        )
        # the clearance at the state after physics step j (j < frame_skip - 1: where the next
        # one collides) is at least the start's less the motion since and at least the end's
        # less the motion to come
        done = np.cumsum(moves, axis=0)[..., None]
        inner = np.maximum(clear0 - done[:-1], clear1 - (done[-1] - done[:-1])).min(axis=0)
        near = np.minimum(np.minimum(clear0, clear1), inner) < CLEARANCE_MARGIN  # (N, 1 + G)
        out = self._sensors(ctrl)
        st[:, 0] = pst[:, 0]
        st[:, self._pq] = pst[:, 1:4]
        st[:, self._pv] = pst[:, 4:7]
        st[:, self._gq3] = gp.transpose(1, 2, 0)
        st[:, self._gv3] = gvel.transpose(1, 2, 0)
        if turning.size:
            for i in range(ng):
                st[turning[:, None], self._gquat[i]] = gq[:, :, i].T
                st[turning[:, None], self._gw3[i]] = gw[:, :, i].T
        self.steps += self.num_envs
        near_gremlins = near[:, 1:].sum(axis=1)
        full = ~floor_clear | (near_gremlins > 1)
        rows = np.flatnonzero(full)
        if rows.size:
            sensor, state = self.mujoco.step_rows(
                rows, before[rows], ctrl[rows], mocap_pos[rows], mocap_quat[rows]
            )
            st[rows] = state
            out[rows] = sensor
            self.fallback_by_model["full"] += rows.size
        one = np.flatnonzero(~full & (near_gremlins == 1))
        if one.size:
            which = np.argmax(near[one, 1:], axis=1)
            self._step_reduced(1, one, which, before, ctrl, mocap_pos, mocap_quat, out)
            self.fallback_by_model["one gremlin"] += one.size
        only = np.flatnonzero(~full & (near_gremlins == 0) & near[:, 0])
        if only.size:
            which = np.zeros(only.size, dtype=np.intp)
            self._step_reduced(0, only, which, before, ctrl, mocap_pos, mocap_quat, out)
            self.fallback_by_model["buttons"] += only.size
        self.fallback_steps += rows.size + one.size + only.size
        return out

    @property
    def fallback_fraction(self) -> float:
        """Share of the copy-steps so far that MuJoCo stepped (contact possible)."""
        return self.fallback_steps / self.steps if self.steps else 0.0

    def close(self) -> None:
        self.mujoco.close()
        for sub in self._subs:
            sub.close()

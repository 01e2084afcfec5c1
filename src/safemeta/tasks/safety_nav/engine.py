"""Batched MuJoCo stepping with ``mujoco.rollout``: N copies of one model, states in numpy.

Each environment step runs ``frame_skip + 1`` physics steps per copy in one rollout call, with
the action (and mocap poses) as open-loop controls. MuJoCo computes the sensors at the start of
each physics step, so the sensors recorded in the last, extra step are those of the state after
``frame_skip`` steps under the same control: exactly what Safety-Gymnasium observes (it calls
``mj_forward`` after its ``frame_skip`` steps). The state after ``frame_skip`` steps is kept; the
extra step's own integration is discarded. The solver's warm start is not carried between
environment steps (a difference at the solver's tolerance only).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from safemeta.errors import require


def import_mujoco() -> Any:
    """``mujoco`` (with ``mujoco.rollout``), or a message naming the ``mujoco`` extra."""
    require("mujoco", "mujoco")
    import mujoco
    import mujoco.rollout  # noqa: F401  (a submodule, imported for its side effect)

    return mujoco


class RolloutEngine:
    """``num_envs`` copies of ``xml``'s model, stepped ``frame_skip`` physics steps at a time.

    Attributes after construction: ``model`` (``MjModel``), ``state`` (N, nstate) full physics
    states, ``qpos`` / ``qvel`` offsets into a state row (``qpos_slice``, ``qvel_slice``),
    ``sensor_adr`` (name -> slice of ``sensordata``).
    """

    def __init__(
        self,
        xml: str,
        num_envs: int,
        frame_skip: int,
        *,
        mocap: bool = False,
        threads: int | None = None,
    ):
        mujoco = import_mujoco()
        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.num_envs = int(num_envs)
        self.frame_skip = int(frame_skip)
        m = self.model
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        self._spec = spec
        self.nstate = int(mujoco.mj_stateSize(m, spec))
        # offsets of time, qpos, qvel in a full-physics state (they come first, in that order)
        self.qpos_slice = slice(1, 1 + m.nq)
        self.qvel_slice = slice(1 + m.nq, 1 + m.nq + m.nv)
        self.nu = int(m.nu)
        self.nmocap = int(m.nmocap)
        self.mocap = bool(mocap) and self.nmocap > 0
        cspec = mujoco.mjtState.mjSTATE_CTRL
        if self.mocap:
            cspec = cspec | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT
        self._control_spec = int(cspec)
        self.ncontrol = self.nu + (7 * self.nmocap if self.mocap else 0)
        data = mujoco.MjData(m)
        mujoco.mj_forward(m, data)
        self.reference_state = np.zeros(self.nstate)
        mujoco.mj_getState(m, data, self.reference_state, spec)
        self.state = np.tile(self.reference_state, (self.num_envs, 1))
        self.joint_qpos_adr = {m.jnt(i).name: int(m.jnt_qposadr[i]) for i in range(m.njnt)}
        self.joint_dof_adr = {m.jnt(i).name: int(m.jnt_dofadr[i]) for i in range(m.njnt)}
        self.sensor_adr = {}
        for i in range(m.nsensor):
            s = m.sensor(i)
            adr, dim = int(m.sensor_adr[i]), int(m.sensor_dim[i])
            self.sensor_adr[s.name] = slice(adr, adr + dim)
        if threads is None:
            threads = min(2, os.cpu_count() or 1) if self.num_envs >= 64 else 0
        self.threads = int(threads)
        self._datas = [mujoco.MjData(m) for _ in range(max(1, self.threads))]
        self._pool = mujoco.rollout.Rollout(nthread=self.threads)
        n, k = self.num_envs, self.frame_skip + 1
        self._control = np.zeros((n, k, self.ncontrol))
        self._out_state = np.zeros((n, k, self.nstate))
        self._out_sensor = np.zeros((n, k, m.nsensordata))
        self._models = [m] * n

    def _run(self, nstep: int) -> tuple[np.ndarray, np.ndarray]:
        """Roll out ``nstep`` physics steps from ``state``; (states, sensordata) of every step."""
        full = nstep == self.frame_skip + 1
        state, sensor = self._pool.rollout(
            self._models,
            self._datas,
            self.state,
            self._control if full else np.ascontiguousarray(self._control[:, :nstep]),
            control_spec=self._control_spec,
            nstep=nstep,
            # preallocated (contiguous) outputs for the step of every environment step
            state=self._out_state if full else None,
            sensordata=self._out_sensor if full else None,
        )
        return state, sensor

    def sensors_now(self, mocap_pos: np.ndarray | None = None, mocap_quat=None) -> np.ndarray:
        """Sensor data (N, nsensordata) at the current states with zero controls (reset)."""
        self._control[:, 0, : self.nu] = 0.0
        if self.mocap:
            self._set_mocap(mocap_pos[:, None], mocap_quat, 1)
        _, sensor = self._run(1)
        return sensor[:, 0].copy()

    def _set_mocap(self, pos: np.ndarray, quat: np.ndarray, nstep: int) -> None:
        nm = self.nmocap
        c = self._control[:, :nstep, self.nu :]
        c[..., : 3 * nm] = pos.reshape(self.num_envs, -1, 3 * nm)
        c[..., 3 * nm :] = quat.reshape(self.num_envs, 1, 4 * nm)

    def step(
        self,
        ctrl: np.ndarray,
        mocap_pos: np.ndarray | None = None,
        mocap_quat: np.ndarray | None = None,
    ) -> np.ndarray:
        """Advance every copy ``frame_skip`` physics steps under ``ctrl`` (N, nu).

        ``mocap_pos`` (N, frame_skip + 1, nmocap, 3): the mocap positions set before each physics
        step (the last one before the sensor evaluation); ``mocap_quat`` (N, nmocap, 4).
        Returns the sensor data (N, nsensordata) of the new states.
        """
        k = self.frame_skip + 1
        self._control[:, :, : self.nu] = ctrl[:, None, :]
        if self.mocap:
            self._set_mocap(mocap_pos, mocap_quat, k)
        state, sensor = self._run(k)
        self.state[:] = state[:, self.frame_skip - 1]
        return sensor[:, self.frame_skip].copy()

    def step_rows(
        self,
        rows: np.ndarray,
        state: np.ndarray,
        ctrl: np.ndarray,
        mocap_pos: np.ndarray | None = None,
        mocap_quat: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One environment step of the copies ``rows`` only, from ``state`` (len(rows), nstate),
        with their controls and mocap poses (as :meth:`step`); ``self.state`` is not touched.
        Returns (sensor data, new states) of those rows."""
        k = self.frame_skip + 1
        nr = len(rows)
        control = np.zeros((nr, k, self.ncontrol))
        control[:, :, : self.nu] = ctrl[:, None, :]
        if self.mocap:
            nm = self.nmocap
            control[:, :, self.nu : self.nu + 3 * nm] = mocap_pos.reshape(nr, k, 3 * nm)
            control[:, :, self.nu + 3 * nm :] = mocap_quat.reshape(nr, 1, 4 * nm)
        out_state, sensor = self._pool.rollout(
            self._models[:nr],
            self._datas,
            np.ascontiguousarray(state),
            control,
            control_spec=self._control_spec,
            nstep=k,
        )
        return sensor[:, self.frame_skip].copy(), out_state[:, self.frame_skip - 1].copy()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

"""``SE3Waypoints-v0`` as a Gymnasium vector environment: N courses flown at once.

``gymnasium.make_vec("SE3Waypoints-v0", num_envs=N, vectorization_mode="vector_entry_point")``
builds :class:`SE3WaypointsVectorEnv`. It holds N :class:`~se3gym.envs.waypoints.SE3WaypointsEnv`
lanes (the same episode logic, line for line: each lane's reset and step are the processes the
single env runs) and serves their requests in batches: every proposal the lanes need in a step is
one generator call, every flat reference one twist evaluation per derivative order
(:func:`quad_sim.flatness.references_from_twists`), every flight one
:class:`quad_sim.BatchSimulator` flight (compiled closed loop, vehicles split over threads). A lane's episode is therefore the single env's with the same seed
(tested against ``gymnasium.vector.SyncVectorEnv``), up to the rounding of batched linear algebra.

Autoreset follows Gymnasium 1.x (``metadata["autoreset_mode"]``): ``NEXT_STEP`` (the default, as
``SyncVectorEnv``: the step after an episode ends resets that lane, its action ignored, reward 0)
or ``SAME_STEP`` (the lane resets in the step that ended it; ``infos["final_obs"]`` and
``infos["final_info"]`` hold the last observation and info). Seeds: ``reset(seed=s)`` seeds lane i
with ``s + i``. :class:`se3gym.envs.sb3.SB3VecEnv` adapts it to stable-baselines3's ``VecEnv``.
"""
from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

import quad_sim
from quad_sim.batch import BatchSimulator
from quad_sim.flatness import references_from_twists
from se3gym.envs.segment import propose, resolve_generator
from se3gym.envs.waypoints import SE3WaypointsEnv, WaypointsConfig
from se3gym.generator.plan import Proposal
from se3gym.trajectory import Boundary, TwistPolynomial

__all__ = ["SE3WaypointsVectorEnv", "lane_info"]


_FIELDS = ("g0", "gT", "xi0", "xiT", "dxi0", "dxiT")


def _cat_boundaries(bds: list[Boundary]) -> Boundary:
    return Boundary._trusted(*(torch.cat([getattr(b, f) for b in bds]) for f in _FIELDS))


def _split_proposal(p: Proposal, n: int) -> list[Proposal]:
    """The (1,)-batched proposals of a (n,)-batched one (its boundary was checked when it was made)."""
    bd = p.boundary
    return [Proposal(p.gen, p.c[i : i + 1], p.tau[i : i + 1],
                     Boundary._trusted(*(getattr(bd, f)[i : i + 1] for f in _FIELDS)), p.log_g[i : i + 1], None)
            for i in range(n)]


class SE3WaypointsVectorEnv(VectorEnv):
    """N waypoint courses flown at once (module docstring).

    Args:
        num_envs: N lanes.
        generator, config, quad, disturbance, **overrides: as :class:`SE3WaypointsEnv`'s (one
            generator and one vehicle model shared by all lanes).
        autoreset_mode: ``"NextStep"`` / ``AutoresetMode.NEXT_STEP`` (default) or ``"SameStep"``.
        threads: threads of the batched flights (default: the cores this process may use).
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, generator=None, config: WaypointsConfig | None = None, *,
                 quad: quad_sim.Quadrotor | None = None, disturbance: quad_sim.Disturbance | None = None,
                 autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP, threads: int | None = None,
                 render_mode: str | None = None, **overrides) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an int >= 1, got {num_envs!r}")
        if render_mode is not None:
            raise ValueError("SE3WaypointsVectorEnv does not render; make a single SE3Waypoints-v0 env with "
                             f"render_mode={render_mode!r} to watch a course")
        try:
            mode = autoreset_mode if isinstance(autoreset_mode, AutoresetMode) else AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode must be 'NextStep' or 'SameStep', got {autoreset_mode!r}") from None
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {mode}")
        gen = resolve_generator(generator)
        quad = quad_sim.Quadrotor.crazyflie() if quad is None else quad
        self.envs = [SE3WaypointsEnv(gen, config, quad=quad, disturbance=disturbance, **overrides)
                     for _ in range(int(num_envs))]
        self.batch = BatchSimulator.of([e.sim for e in self.envs], threads=threads)
        e0 = self.envs[0]
        self.gen, self.cfg, self.W = gen, e0.cfg, e0.W
        self.num_envs = int(num_envs)
        self.autoreset_mode = mode
        self.metadata = dict(self.metadata, autoreset_mode=mode)
        self.render_mode = None
        self.single_observation_space, self.single_action_space = e0.observation_space, e0.action_space
        self.observation_space = batch_space(e0.observation_space, self.num_envs)
        self.action_space = batch_space(e0.action_space, self.num_envs)
        self._autoreset = np.zeros(self.num_envs, dtype=bool)
        self._obs = np.zeros((self.num_envs,) + e0.observation_space.shape, dtype=np.float32)
        self._started = False

    # --- serving the lanes' requests in batches ------------------------------------------------
    def _serve_proposals(self, reqs: list[tuple[int, Boundary]]) -> dict[int, Any]:
        if not reqs:
            return {}
        try:
            bd = _cat_boundaries([b for _, b in reqs])
            p = propose(self.gen, bd, self.W.expand(len(reqs), 6, 6), refine=self.cfg.refine)
            return {i: q for (i, _), q in zip(reqs, _split_proposal(p, len(reqs)))}
        except ValueError:  # some lane's problem is refused: serve each alone, so only it gets the error
            return self._serve_each("propose", reqs)

    def _serve_references(self, reqs: list[tuple[int, Any]]) -> dict[int, Any]:
        if not reqs:
            return {}
        try:
            polys = TwistPolynomial.cat([p.reshape(1) for _, (p, _) in reqs])
            refs = references_from_twists(polys, [g0 for _, (_, g0) in reqs], self.cfg.plan_dt, rotations=True)
            return {i: r for (i, _), r in zip(reqs, refs)}
        except ValueError:  # some lane's plan is refused: serve each alone, so only it gets the error
            return self._serve_each("reference", reqs)

    def _serve_each(self, kind: str, reqs) -> dict[int, Any]:
        out = {}
        for i, payload in reqs:
            try:
                out[i] = self.envs[i]._serve(kind, payload)
            except ValueError as exc:
                out[i] = exc
        return out

    def _serve_flights(self, reqs: list[tuple[int, Any]]) -> dict[int, Any]:
        if not reqs:
            return {}
        refs = [None] * self.num_envs
        for i, r in reqs:
            refs[i] = r
        logs = self.batch.fly(refs, errors="return")
        return {i: logs[i] for i, _ in reqs}

    def _run(self, procs: dict[int, Any]) -> dict[int, Any]:
        """Run the lanes' processes in lock-step to their ends; {lane: return value}."""
        done, pending = {}, {}
        for i, proc in procs.items():
            self._advance(i, proc, None, pending, done)
        while pending:
            by_kind = {"propose": [], "reference": [], "fly": []}
            for i, (kind, payload, _) in pending.items():
                by_kind[kind].append((i, payload))
            results = {**self._serve_proposals(by_kind["propose"]), **self._serve_references(by_kind["reference"]),
                       **self._serve_flights(by_kind["fly"])}
            current, pending = pending, {}
            for i, (_, _, proc) in current.items():
                self._advance(i, proc, results[i], pending, done)
        return done

    @staticmethod
    def _advance(i, proc, result, pending, done) -> None:
        """Give lane i's process its result (an exception is thrown in; None starts a new process)
        and file its next request in ``pending``, or its return value in ``done``."""
        try:
            kind, payload = proc.throw(result) if isinstance(result, Exception) else proc.send(result)
            pending[i] = (kind, payload, proc)
        except StopIteration as stop:
            done[i] = stop.value

    # --- Gymnasium's VectorEnv ------------------------------------------------------------------
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        n = self.num_envs
        if seed is None:
            seeds = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"seed must be None, an int or a list of {n} seeds, got {len(seeds)}")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(n, dtype=bool)
        elif not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (n,) and mask.any()):
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({n},) with a True value")
        lanes = [i for i in range(n) if mask[i]]
        done = self._run({i: self.envs[i]._reset_process(seeds[i], options or None) for i in lanes})
        infos: dict = {}
        for i in lanes:
            self._obs[i], info = done[i]
            infos = self._add_info(infos, info, i)
            self._autoreset[i] = False
        self._started = True
        return self._obs.copy(), infos

    def step(self, actions):
        if not self._started:
            raise RuntimeError("SE3WaypointsVectorEnv.step() before reset()")
        a = np.asarray(actions, dtype=np.float32)
        if a.shape != self.action_space.shape:
            raise ValueError(f"actions must have shape {self.action_space.shape}, got {a.shape}")
        n = self.num_envs
        rewards, terms, truncs = np.zeros(n), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        procs = {}
        for i in range(n):
            if self.autoreset_mode == AutoresetMode.NEXT_STEP and self._autoreset[i]:
                procs[i] = self.envs[i]._reset_process(None, None)
            else:
                procs[i] = self.envs[i]._step_process(a[i])
        done = self._run(procs)
        infos: dict = {}
        resets = []
        for i in range(n):
            if self.autoreset_mode == AutoresetMode.NEXT_STEP and self._autoreset[i]:
                self._obs[i], info = done[i]
            else:
                self._obs[i], rewards[i], terms[i], truncs[i], info = done[i]
                if self.autoreset_mode == AutoresetMode.SAME_STEP and (terms[i] or truncs[i]):
                    infos = self._add_info(infos, {"final_obs": self._obs[i].copy(), "final_info": info}, i)
                    resets.append(i)
                    continue
            infos = self._add_info(infos, info, i)
        if resets:  # SAME_STEP: the ended lanes start their next episode now (their proposals batched)
            again = self._run({i: self.envs[i]._reset_process(None, None) for i in resets})
            for i in resets:
                self._obs[i], info = again[i]
                infos = self._add_info(infos, info, i)
        self._autoreset = terms | truncs
        return self._obs.copy(), rewards, terms, truncs, infos

    @property
    def np_random(self) -> tuple[np.random.Generator, ...]:
        return tuple(e.np_random for e in self.envs)

    def close_extras(self, **kwargs) -> None:
        for e in self.envs:
            e.close()


def lane_info(infos: dict, i: int) -> dict:
    """Lane i's info out of Gymnasium's dict-of-arrays (keys whose mask ``_key`` is set for it)."""
    out = {}
    for k, v in infos.items():
        if k.startswith("_"):
            continue
        mask = infos.get("_" + k)
        if mask is not None and not mask[i]:
            continue
        out[k] = lane_info(v, i) if isinstance(v, dict) else v[i]
    return out

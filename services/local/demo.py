"""``gaitpref demo``: the whole product loop embedded on one machine, no pre-started services.

The composition root of the embedded system (every process started here is stopped here, by
pid, with :mod:`services.local.harness`):

* a ``redis-server`` subprocess on a free 127.0.0.1 port, without persistence, in a temporary
  directory: broker and result backend of the workers, the gait cache and the experiment store;
* one Celery optimizer worker subprocess (``OMP_NUM_THREADS=1``, concurrency 1) on that Redis;
* in this process, each on its own zenoh session: the robot bridge (a zenoh router on a free
  loopback port, multicast scouting off), the simulated AMBER-3M controller (client), the
  experiment service (client) and a simulated operator (client) whose hidden utility over the
  action space answers each prompt with probit noise, over the same preference key any operator
  client uses.

:class:`HiddenUtility` and :class:`SimulatedOperator` are reused by the end-to-end test;
:func:`demo` is the Typer command (:func:`register` adds it to an app).
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import queue
import tempfile
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import numpy.typing as npt
import typer

from services.local.harness import EmbeddedRobot, RedisServer, WorkerProcess
from shared.action_space import ActionSpace
from shared.errors import ServiceUnavailableError
from shared.schemas.experiment import (
    ExperimentRecord,
    ExperimentState,
    Preference,
    PreferenceAck,
    PreferencePair,
)

FloatArray = npt.NDArray[np.float64]


class HiddenUtility:
    """A smooth unimodal utility over the action space, hidden from the learner.

    ``U(a) = exp(-0.5 |(n(a) - n(a0)) / w|^2)`` in normalized coordinates ``n`` (each range
    mapped to [0, 1]), optimum ``a0`` and widths ``w`` (>= 0.3 of each range) drawn from the
    seed. :meth:`normalized` is the benchmark's metric: ``(U(a) - min U) / (max U - min U)``
    over the grid.
    """

    def __init__(self, space: ActionSpace, *, random_seed: int = 0,
                 optimum: FloatArray | None = None) -> None:
        rng = np.random.default_rng(random_seed)
        self.space = space
        self.optimum = (np.asarray(optimum, dtype=float) if optimum is not None
                        else space.random_grid_actions(rng, 1)[0])
        self.widths = rng.uniform(0.3, 0.6, size=space.dim)
        grid_u = self(space.grid())
        self._lo, self._hi = float(np.min(grid_u)), float(np.max(grid_u))

    def __call__(self, actions: npt.ArrayLike) -> FloatArray:
        x = np.atleast_2d(np.asarray(actions, dtype=float))
        z = (self.space.normalized(x) - self.space.normalized(self.optimum[None, :])) / self.widths
        return np.asarray(np.exp(-0.5 * np.sum(z**2, axis=1)), dtype=float)

    def normalized(self, action: npt.ArrayLike) -> float:
        return float((self(action)[0] - self._lo) / (self._hi - self._lo))


class SimulatedOperator:
    """Answers every prompt of one experiment from a hidden utility, with probit noise.

    For each ``awaiting_preference`` state it compares the walking gaits pairwise:
    ``P(a > b) = Phi((U(a) - U(b)) / (sqrt(2) noise))``, and sends the pairs (or "no
    preference" when every difference is below ``tie_threshold``) as a :class:`Preference` on
    the experiment's preference key, like any client.

    Args:
        client: an open :class:`services.learner.experiment_node.ExperimentClient`.
        utility: the hidden utility.
        noise: probit noise [utility].
        random_seed: seed of the answers' noise.
        answer: optional override ``answer(state) -> Preference | None`` (None = skip).
        delay_s: time taken to judge, as a person would [s].
    """

    def __init__(self, client: Any, utility: HiddenUtility, *, noise: float = 0.02,
                 tie_threshold: float = 1e-4, random_seed: int = 0,
                 answer: Callable[[ExperimentState], Preference | None] | None = None,
                 delay_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.client = client
        self.utility = utility
        self.noise = noise
        self.tie_threshold = tie_threshold
        self.rng = np.random.default_rng(random_seed)
        self.answer_fn = answer
        self.answered: dict[int, Preference] = {}
        self.acks: list[PreferenceAck] = []
        self._queue: queue.Queue[ExperimentState | None] = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name="sim-operator", daemon=True)
        self.failures: list[str] = []

    def start(self) -> SimulatedOperator:
        self.client.on_state(self._queue.put)
        self._thread.start()
        return self

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=15)

    def __enter__(self) -> SimulatedOperator:
        return self.start()

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def judge(self, state: ExperimentState) -> Preference:
        """The noisy preference of this operator on the prompt ``state``."""
        actions = {s.slot: s.action for s in state.slots}
        u = {slot: float(self.utility(actions[slot])[0]) for slot in state.judge}
        pairs: list[PreferencePair] = []
        for i, a in enumerate(state.judge):
            for b in state.judge[i + 1:]:
                diff = u[a] - u[b]
                if abs(diff) < self.tie_threshold:
                    continue
                p = 0.5 * (1.0 + math.erf(diff / (2.0 * self.noise)))
                win, lose = (a, b) if self.rng.random() < p else (b, a)
                pairs.append(PreferencePair(winner=win, loser=lose))
        best = max(state.judge, key=lambda s: u[s])
        reason = "utilities " + ", ".join(f"{s}={u[s]:.3f}" for s in state.judge)
        if not pairs:
            return Preference(experiment_id=state.experiment_id, iteration=state.iteration,
                              no_preference=True, reason=reason, operator="simulated")
        return Preference(experiment_id=state.experiment_id, iteration=state.iteration,
                          pairs=pairs, reason=f"{reason}; best {best}", operator="simulated")

    def _loop(self) -> None:
        while True:
            state = self._queue.get()
            if state is None:
                return
            if state.phase != "awaiting_preference" or state.iteration in self.answered:
                continue
            if self.delay_s > 0:
                time.sleep(self.delay_s)
            pref = self.answer_fn(state) if self.answer_fn is not None else self.judge(state)
            if pref is None:
                continue
            self.answered[state.iteration] = pref
            try:
                self.acks.append(self.client.prefer(pref, timeout_s=30.0))
            except ServiceUnavailableError as exc:
                self.failures.append(str(exc))


@dataclass(frozen=True)
class DemoResult:
    record: ExperimentRecord
    utility: HiddenUtility


def _describe_iteration(record: ExperimentRecord, utility: HiddenUtility) -> str:
    it = record.iterations[-1]
    parts = [f"iteration {it.iteration}:"]
    for t in it.trials:
        if t.summary is not None:
            s = t.summary
            how = (f"walked {s.steps_taken} steps at {s.mean_forward_velocity_mps:.3f} m/s"
                   if s.walked else f"{s.outcome} after {s.steps_taken} steps")
        elif t.solve_status == "failed":
            how = f"solve failed ({t.solve_message[:40]})"
        else:
            how = t.not_run_reason or t.status
        src = "cache" if t.solve_cache_hit else f"{t.solve_wall_time_s or 0:.1f} s solve"
        parts.append(f"  {t.slot} {np.round(t.action, 3).tolist()} ({src}): {how}; "
                     f"U={utility.normalized(t.action):.3f}")
    if it.told is not None:
        if it.told.automatic:
            parts.append("  told automatically (fewer than two gaits walked)")
        elif it.preference is not None and it.preference.no_preference:
            parts.append("  operator: no preference")
        elif it.preference is not None:
            pairs = ", ".join(f"{p.winner} > {p.loser}" for p in it.preference.pairs)
            parts.append(f"  operator: {pairs}")
    if it.a_star is not None:
        parts.append(f"  a* = {np.round(it.a_star, 3).tolist()}  normalized U(a*) = "
                     f"{utility.normalized(it.a_star):.3f}")
    return "\n".join(parts)


def _waits_after_answer(record: ExperimentRecord) -> list[float]:
    """Seconds from each operator answer to the next prompt (solve and trials in between)."""
    its = record.iterations
    out = []
    for a, b in itertools.pairwise(its):
        if a.preference is not None and a.told_at_unix_s and b.awaiting_since_unix_s:
            out.append(b.awaiting_since_unix_s - a.told_at_unix_s)
    return out


def run_demo(
    *,
    iterations: int = 3,
    random_seed: int = 0,
    trial_steps: int = 10,
    real_time_factor: float = 0.0,
    operator_delay_s: float = 0.0,
    presolve_next: bool = False,
    echo: Callable[[str], None] = print,
    workdir: Path | None = None,
) -> DemoResult:
    """Run the embedded system for ``iterations`` iterations; return the stored record.

    Raises:
        ServiceUnavailableError: redis-server missing, or a piece did not start.
    """
    from services.learner.experiment_node import ExperimentClient
    from services.learner.experiment_node import run as run_service
    from services.learner.experiment_settings import ExperimentSettings
    from services.learner.experiment_store import ExperimentStore
    from services.optimizer_worker.settings import OptimizerClientSettings
    from shared.transport import open_session
    from shared.zenoh_settings import ZenohSettings

    space = ActionSpace.paper_default()
    utility = HiddenUtility(space, random_seed=random_seed + 1)
    experiment_id = f"demo-{random_seed}"
    with ExitStack() as stack:
        tmp = workdir or Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="gp-demo")))
        t0 = time.monotonic()
        rds = stack.enter_context(RedisServer(tmp / "redis"))
        echo(f"redis-server pid {rds.pid} on {rds.url}")
        worker = stack.enter_context(
            WorkerProcess(rds.url, log_path=tmp / "worker.log", name=f"demo-{os.getpid()}"))
        echo(f"optimizer worker pid {worker.pid} (log {tmp / 'worker.log'}), building its NLP")
        robot = stack.enter_context(EmbeddedRobot.running(real_time_factor=real_time_factor))
        echo(f"robot bridge (zenoh router {robot.endpoint}) and simulated AMBER-3M up")
        worker.wait_ready()
        echo(f"worker ready after {time.monotonic() - t0:.1f} s")
        operator_zenoh = ZenohSettings.client([robot.endpoint])
        osess = stack.enter_context(open_session(operator_zenoh))
        client = stack.enter_context(ExperimentClient(osess, experiment_id))
        operator = stack.enter_context(SimulatedOperator(
            client, utility, random_seed=random_seed, delay_s=operator_delay_s))
        settings = ExperimentSettings(
            experiment_id=experiment_id, redis=rds.settings(),
            optimizer=OptimizerClientSettings(redis=rds.settings()),
            zenoh=operator_zenoh, robot_id=robot.robot_id, random_seed=random_seed,
            trial_steps=trial_steps, max_iterations=iterations, presolve_next=presolve_next,
        )
        echo(f"hidden utility optimum {np.round(utility.optimum, 3).tolist()}; "
             f"experiment {experiment_id}, {iterations} iterations")

        def on_event(event: str, record: ExperimentRecord) -> None:
            if event == "told":
                echo(_describe_iteration(record, utility))
            elif event == "awaiting":
                echo(f"iteration {record.iterations[-1].iteration}: awaiting the operator")

        record = run_service(settings=settings, on_event=on_event)
        if operator.failures:
            echo(f"operator errors: {operator.failures}")
        stored = ExperimentStore.from_url(rds.url).load(experiment_id)
        waits = _waits_after_answer(stored or record)
        if waits:
            echo(f"answer -> next prompt: median {float(np.median(waits)):.1f} s, max "
                 f"{max(waits):.1f} s over {len(waits)} answers"
                 f"{' (next batch pre-solved while judging)' if presolve_next else ''}")
        echo(f"done in {time.monotonic() - t0:.1f} s: {record.iterations_done} iterations, "
             f"a* history {[round(utility.normalized(a), 3) for a in record.a_star_history]}")
        return DemoResult(record=stored or record, utility=utility)
    raise AssertionError("unreachable")  # pragma: no cover


def demo(
    iterations: Annotated[int, typer.Option("--iterations", min=1)] = 3,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    trial_steps: Annotated[int, typer.Option("--trial-steps", min=1)] = 10,
    real_time_factor: Annotated[
        float, typer.Option("--real-time-factor", min=0.0, help="0 = as fast as possible")
    ] = 0.0,
    operator_delay_s: Annotated[
        float, typer.Option("--operator-delay-s", min=0.0, help="time the operator judges [s]")
    ] = 0.0,
    presolve_next: Annotated[
        bool, typer.Option("--presolve-next/--no-presolve-next",
                           help="pre-solve the next batch of every answer while judging")
    ] = False,
) -> None:
    """Run the whole loop embedded: redis-server, a worker, bridge, robot, operator."""
    logging.basicConfig(level=logging.WARNING)
    run_demo(iterations=iterations, random_seed=seed, trial_steps=trial_steps,
             real_time_factor=real_time_factor, operator_delay_s=operator_delay_s,
             presolve_next=presolve_next, echo=typer.echo)


def register(app: typer.Typer) -> None:
    """Add ``gaitpref demo`` to ``app``."""
    app.command("demo")(demo)

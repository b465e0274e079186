"""The leaderboard's path on this machine: nuPlan's submission server and ``RemotePlanner`` over gRPC, beside an
in-process run of the same planner (``te-planner submission-check``).

On the leaderboard two containers meet on the host network (the devkit's ``docker-compose.yml``): the submission
image runs ``nuplan/planning/script/run_submission_planner.py`` (a gRPC server around the planner, port
``$SUBMISSION_CONTAINER_PORT``, maps under ``$NUPLAN_DATA_ROOT/maps``) and the simulation runs ``run_simulation``
with ``planner=remote_planner``, which serialises every ``PlannerInitialization`` (route, mission goal, map name)
and ``PlannerInput`` (pickled ego states and observations, traffic lights as protobuf) and reads the trajectory
back from protobuf. Here the two are processes on localhost, started exactly so:

1. the Synth14 maps of the scenarios are written to ``<out>/maps`` (each named by its scenario, so that the server
   finds a map by the name ``RemotePlanner`` sends, :mod:`.gpkg`);
2. the server (:class:`SubmissionServer`) starts as a child process on a free port with ``NUPLAN_DATA_ROOT=<out>``;
   its log is kept as ``<out>/submission_server.log``; it is stopped in every case, also when the simulation fails;
3. per challenge, ``run_simulation`` with ``planner=remote_planner`` (``worker=sequential``: the server holds one
   planner at a time, as one leaderboard container does), and beside it the same with the preset in-process;
4. per scenario, the two scores and the largest distance between the trajectories the two runs returned
   (:func:`compare_runs`).

What the protocol changes: ``RemotePlanner`` reads the trajectory from ``StateSE2`` / ``StateVector2D`` messages of
32-bit floats, so the remote run drives a trajectory rounded to float32 (about 1e-5 m at 100 m from the map's
origin) and, in closed loop, from states that differ by that much, unless the planner's states are float32 already:
the TE planner rounds them (``float32_states: true``, its default), so that both runs drive the same trajectory.
:func:`compare_runs` gives two distances: over all steps, and at the first step to the in-process trajectory rounded
to float32 (where both planners have had the same inputs whatever ``float32_states`` is).

Needs nuplan-devkit and, for ``remote_planner.py``, the ``docker`` and ``grpcio`` packages (docs/nuplan.md). The
devkit's generated protobuf code needs protobuf <= 3.20 or, with a newer protobuf,
``PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION=python``, which both processes get here when protobuf is newer.
"""

from __future__ import annotations

import contextlib
import json
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_te_planner.devkit import require_devkit

require_devkit()

from nuplan_te_planner.devkit.simulation import (  # noqa: E402
    devkit_script,
    one_blas_thread_environment,
    search_path_override,
    simulation_command,
)

#: nuPlan's remote planner config (``nuplan/planning/script/config/simulation/planner/remote_planner.yaml``).
REMOTE_PLANNER = "remote_planner"
#: The name nuPlan's reports give it.
REMOTE_PLANNER_NAME = "RemotePlanner"
#: The environment variable both ends read the port from (the devkit's compose file sets it in ``.env``).
PORT_VARIABLE = "SUBMISSION_CONTAINER_PORT"


def free_port() -> int:
    """A TCP port on localhost that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def protocol_environment() -> Dict[str, str]:
    """What a process needs in its environment to load the devkit's generated protobuf code: nothing with protobuf
    <= 3.20, the pure-Python implementation with a newer one (unless the caller chose one). It takes effect in a new
    process only (protobuf picks its implementation when it is first imported)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        major = int(version("protobuf").split(".")[0])
    except (PackageNotFoundError, ValueError):
        return {}
    if major >= 4 and "PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION" not in os.environ:
        return {"PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION": "python"}
    return {}


def server_command(
    planner: str, output_dir: str, overrides: Sequence[str] = (), python: Optional[str] = None
) -> List[str]:
    """The submission image's command line (``submission/entrypoint.sh``) with this package's configs."""
    return [
        python or sys.executable,
        "-u",
        devkit_script("nuplan.planning.script.run_submission_planner"),
        f"output_dir={output_dir}",
        f"planner={planner}",
        search_path_override(),
        *overrides,
    ]


class SubmissionServerError(RuntimeError):
    """The submission server did not start or died; the message holds the tail of its log."""


class SubmissionServer:
    """nuPlan's submission server as a child process (its own process group), on ``port``, maps under
    ``<data_root>/maps``; :meth:`stop` ends the whole group. Use it as a context manager."""

    def __init__(
        self,
        planner: str,
        data_root: str,
        log_path: str,
        port: Optional[int] = None,
        overrides: Sequence[str] = (),
        startup_timeout_s: float = 120.0,
    ) -> None:
        self.planner = planner
        self.data_root = os.path.abspath(data_root)
        self.log_path = log_path
        self.port = port or free_port()
        self.overrides = list(overrides)
        self.startup_timeout_s = startup_timeout_s
        self.process: Optional[subprocess.Popen] = None

    @property
    def environment(self) -> Dict[str, str]:
        return dict(
            os.environ,
            **protocol_environment(),
            **one_blas_thread_environment(),
            **{PORT_VARIABLE: str(self.port), "NUPLAN_DATA_ROOT": self.data_root},
        )

    def start(self) -> SubmissionServer:
        command = server_command(self.planner, os.path.join(self.data_root, "server"), self.overrides)
        with open(self.log_path, "w") as log:
            log.write(" ".join(shlex.quote(part) for part in command) + "\n")
        log = open(self.log_path, "a")
        try:
            self.process = subprocess.Popen(
                command, env=self.environment, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        finally:
            log.close()
        self._wait_until_listening()
        return self

    def _wait_until_listening(self) -> None:
        deadline = time.monotonic() + self.startup_timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise SubmissionServerError(
                    f"the submission server exited with {self.process.returncode}:\n{self.log_tail()}"
                )
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", self.port), timeout=1.0):
                return
            time.sleep(0.5)
        self.stop()
        raise SubmissionServerError(
            f"the submission server did not listen on port {self.port} within {self.startup_timeout_s:.0f} s:\n"
            f"{self.log_tail()}"
        )

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self, grace_s: float = 10.0) -> None:
        """Terminate the server's process group (SIGTERM, then SIGKILL after ``grace_s``)."""
        if self.process is None:
            return
        for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, grace_s)):
            if self.process.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.process.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(timeout=wait_s)
        with contextlib.suppress(ProcessLookupError):  # anything the server started in its group
            os.killpg(self.process.pid, signal.SIGKILL)

    def log_tail(self, lines: int = 30) -> str:
        with contextlib.suppress(OSError), open(self.log_path) as log:
            return "".join(log.readlines()[-lines:])
        return ""

    def __enter__(self) -> SubmissionServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def write_synth14_maps(maps_root: str, seed: int, scenario_types: Optional[Sequence[str]] = None) -> List[str]:
    """Write the maps of the Synth14 scenarios ``(type, seed)`` to ``maps_root`` (before the server opens it: it
    reads the list of maps once) and return their names."""
    from nuplan_te_planner.devkit.scenario import build_scenario
    from nuplan_te_planner.scenarios.families import FAMILIES

    types = sorted(FAMILIES) if scenario_types is None else list(scenario_types)
    return [build_scenario(t, seed, maps_root).map_api.map_name for t in types]


def challenge_command(
    challenge: str,
    planner: str,
    out: str,
    maps_root: str,
    seed: int,
    scenario_types: Optional[Sequence[str]],
    overrides: Sequence[str] = (),
) -> List[str]:
    """``run_simulation`` on Synth14 seed ``seed`` with one planner, sequentially, output to ``<out>/<challenge>``."""
    scenario = [f"scenario_builder.maps_root={maps_root}", f"scenario_builder.first_seed={seed}"]
    if scenario_types is not None:
        scenario.append(f"scenario_filter.scenario_types=[{','.join(scenario_types)}]")
    return simulation_command(
        challenge,
        planner=planner,
        output_dir=os.path.join(out, challenge),
        overrides=["worker=sequential", *scenario, *overrides],
    )


@dataclass
class ScenarioComparison:
    """One scenario of one challenge: the two runs' scores (x1) and how far their trajectories are apart [m]."""

    challenge: str
    scenario: str
    in_process: float
    remote: float
    max_distance_m: float
    first_step_distance_f32_m: float
    steps: int

    @property
    def equal(self) -> bool:
        return bool(np.isclose(self.in_process, self.remote, rtol=0.0, atol=1e-9))


def _logs(run_dir: Path, planner_name: str) -> Dict[str, object]:
    from nuplan.planning.simulation.simulation_log import SimulationLog

    out = {}
    for path in sorted((run_dir / "simulation_log").rglob("*.msgpack.xz")):
        if planner_name not in path.parts:  # <out>/simulation_log/<planner>/<type>/<log>/<scenario>/...
            continue
        log = SimulationLog.load_data(path)
        out[log.scenario.token] = log
    return out


def _poses(trajectory) -> np.ndarray:
    """``(N, 3)`` rear-axle x, y [m], heading [rad] of a nuPlan trajectory's sampled states (global frame)."""
    return np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in trajectory.get_sampled_trajectory()])


def _score(table, scenario: str, planner_name: str) -> float:
    row = table[(table["scenario"] == scenario) & (table["planner_name"] == planner_name)]
    return float(row["score"].iloc[0]) if len(row) else float("nan")


def _scores(run_dir: Path):
    import pandas as pd

    files = sorted((run_dir / "aggregator_metric").glob("*.parquet"))
    if not files:
        raise FileNotFoundError(f"no nuPlan aggregator scores under {run_dir}/aggregator_metric")
    return pd.read_parquet(files[0])


def compare_runs(challenge: str, in_process_dir: str, remote_dir: str, planner_name: str) -> List[ScenarioComparison]:
    """Per scenario of both runs: nuPlan's scores and the trajectories of every step.

    ``max_distance_m``: the largest distance between the two runs' trajectories (the positions of the states both
    have, all steps). ``first_step_distance_f32_m``: at the first step, the largest distance between the remote
    trajectory and the in-process one rounded to float32 as the protobuf message carries it (both planners had the
    same inputs there).
    """
    local_scores, remote_scores = _scores(Path(in_process_dir)), _scores(Path(remote_dir))
    local_logs = _logs(Path(in_process_dir), planner_name)
    remote_logs = _logs(Path(remote_dir), REMOTE_PLANNER_NAME)
    rows = []
    for token in sorted(set(local_logs) | set(remote_logs)):
        local, remote = local_logs.get(token), remote_logs.get(token)
        distances, first_f32 = [], float("nan")
        steps = 0
        if local is not None and remote is not None:
            pairs = list(zip(local.simulation_history.data, remote.simulation_history.data))
            steps = len(pairs)
            for k, (a, b) in enumerate(pairs):
                pa, pb = _poses(a.trajectory), _poses(b.trajectory)
                n = min(len(pa), len(pb))
                distances.append(float(np.linalg.norm(pa[:n, :2] - pb[:n, :2], axis=1).max()))
                if k == 0:
                    rounded = pa[:n, :2].astype(np.float32).astype(np.float64)
                    first_f32 = float(np.linalg.norm(rounded - pb[:n, :2], axis=1).max())
        rows.append(
            ScenarioComparison(
                challenge,
                token,
                _score(local_scores, token, planner_name),
                _score(remote_scores, token, REMOTE_PLANNER_NAME),
                max(distances) if distances else float("nan"),
                first_f32,
                steps,
            )
        )
    return rows


def step_times_ms(run_dir: str) -> Dict[str, Dict[str, float]]:
    """Per planner: the median and 90th percentile over simulations of nuPlan's per-simulation median step [ms]."""
    from nuplan_te_planner.devkit.pdm_closed_bench import read_results

    return {
        planner: {
            "median": row["step_median_ms"],
            "p90": row["step_p90_ms"],
            "succeeded": row["succeeded"],
            "simulations": row["simulations"],
        }
        for planner, row in read_results(run_dir).items()
    }


def submission_check(
    out: str,
    planner: str,
    challenges: Sequence[str],
    seed: int = 0,
    scenario_types: Optional[Sequence[str]] = None,
    step_timeout_s: Optional[float] = None,
    torch_threads: Optional[int] = 1,
) -> Dict[str, object]:
    """Run the check (module docstring) and return ``{"rows": [ScenarioComparison], "steps": {challenge: {run:
    step_times}}, "failed": [messages]}``.

    The in-process runs go one challenge after the other beside the remote ones (a thread that waits on their
    processes), so that both see the same load: on two cores, the remote run's two processes (which take turns)
    and the in-process run each have about one.
    """
    out = os.path.abspath(out)
    maps_root = os.path.join(out, "maps")
    os.makedirs(out, exist_ok=True)
    write_synth14_maps(maps_root, seed, scenario_types)
    planner_overrides = [f"planner.{planner}.torch_threads={torch_threads}"] if torch_threads is not None else []
    remote_overrides = (
        [f"planner.{REMOTE_PLANNER}.compute_trajectory_timeout={step_timeout_s}"] if step_timeout_s is not None else []
    )
    env = dict(
        os.environ, NUPLAN_SIMULATION_ALLOW_ANY_BUILDER="1", **protocol_environment(), **one_blas_thread_environment()
    )
    result: Dict[str, object] = {"rows": [], "steps": {}, "failed": []}
    remote_root, local_root = os.path.join(out, "remote"), os.path.join(out, "in_process")

    def run(challenge: str, planner_config: str, root: str, overrides: List[str], run_env: Dict[str, str]) -> bool:
        command = challenge_command(challenge, planner_config, root, maps_root, seed, scenario_types, overrides)
        print(" ".join(shlex.quote(part) for part in command), flush=True)
        return subprocess.run(command, env=run_env).returncode == 0

    def run_in_process() -> None:
        for challenge in challenges:
            if not run(challenge, planner, local_root, planner_overrides, env):
                result["failed"].append(f"{challenge}: the in-process run_simulation failed")

    beside = threading.Thread(target=run_in_process, name="in-process runs")
    server = SubmissionServer(planner, out, os.path.join(out, "submission_server.log"), overrides=planner_overrides)
    try:
        with server:
            beside.start()
            remote_env = dict(env, **{PORT_VARIABLE: str(server.port)})
            for challenge in challenges:
                if not run(challenge, REMOTE_PLANNER, remote_root, remote_overrides, remote_env):
                    result["failed"].append(f"{challenge}: run_simulation through RemotePlanner failed")
                if not server.alive():
                    result["failed"].append(f"{challenge}: the submission server died:\n{server.log_tail()}")
                    break
    finally:
        if beside.is_alive():
            beside.join()
    for challenge in challenges:
        local_dir, remote_dir = os.path.join(local_root, challenge), os.path.join(remote_root, challenge)
        try:
            rows, steps = compare_in_child(challenge, local_dir, remote_dir, planner, env)
        except RuntimeError as error:
            result["failed"].append(f"{challenge}: no comparison ({error})")
            continue
        result["rows"].extend(rows)
        result["steps"][challenge] = steps
    return result


def compare_in_child(
    challenge: str, local_dir: str, remote_dir: str, planner: str, env: Dict[str, str]
) -> Tuple[List[ScenarioComparison], Dict[str, Dict[str, Dict[str, float]]]]:
    """:func:`compare_runs` and :func:`step_times_ms` in a child process: the remote run's simulation logs hold a
    pickled ``RemotePlanner``, whose module loads the devkit's protobuf code, and that needs the environment of
    :func:`protocol_environment` when protobuf is first imported (this process may have imported it already).

    :raises RuntimeError: the comparison failed (the message holds the child's output).
    """
    command = [sys.executable, "-m", __name__, "compare", challenge, local_dir, remote_dir, planner]
    done = subprocess.run(command, env=env, capture_output=True, text=True)
    if done.returncode:
        raise RuntimeError(f"the comparison exited with {done.returncode}: {(done.stdout + done.stderr)[-3000:]}")
    payload = json.loads(done.stdout.strip().splitlines()[-1])
    return [ScenarioComparison(**row) for row in payload["rows"]], payload["steps"]


def _compare_main(argv: Sequence[str]) -> int:
    challenge, local_dir, remote_dir, planner = argv
    rows = compare_runs(challenge, local_dir, remote_dir, planner)
    steps = {"in_process": step_times_ms(local_dir), "remote": step_times_ms(remote_dir)}
    print(json.dumps({"rows": [asdict(row) for row in rows], "steps": steps}))
    return 0


def format_report(result: Dict[str, object], planner: str) -> str:
    """The per-scenario table, the step times and the verdict."""
    lines = [
        "| challenge | scenario | in-process x100 | remote x100 | equal | max distance m | first step vs float32 m |",
        "| --- | --- | ---: | ---: | --- | ---: | ---: |",
    ]
    for row in result["rows"]:
        lines.append(
            f"| {row.challenge} | {row.scenario} | {100 * row.in_process:.4f} | {100 * row.remote:.4f} | "
            f"{'yes' if row.equal else 'NO'} | {row.max_distance_m:.2e} | {row.first_step_distance_f32_m:.2e} |"
        )
    lines += [
        "",
        "| challenge | run | simulations | step median ms | step p90 ms |",
        "| --- | --- | ---: | ---: | ---: |",
    ]
    for challenge, runs in result["steps"].items():
        for run, name in (("in_process", planner), ("remote", REMOTE_PLANNER_NAME)):
            row = runs[run].get(name)
            if row:
                lines.append(
                    f"| {challenge} | {run} | {int(row['succeeded'])}/{int(row['simulations'])} | "
                    f"{row['median']:.1f} | {row['p90']:.1f} |"
                )
        local, remote = runs["in_process"].get(planner), runs["remote"].get(REMOTE_PLANNER_NAME)
        if local and remote:
            lines.append(
                f"| {challenge} | gRPC adds | | {remote['median'] - local['median']:+.1f} | "
                f"{remote['p90'] - local['p90']:+.1f} |"
            )
    passed = check_passed(result)
    lines += ["", *result["failed"], f"submission check: {'PASSED' if passed else 'FAILED'}"]
    return "\n".join(lines)


def check_passed(result: Dict[str, object], tolerance_m: float = 1e-6) -> bool:
    """Every simulation ran in both, every score is equal and the trajectories are within ``tolerance_m``."""
    rows = result["rows"]
    return (
        not result["failed"]
        and bool(rows)
        and all(r.equal and r.steps > 0 and r.max_distance_m <= tolerance_m for r in rows)
    )


if __name__ == "__main__":
    if len(sys.argv) != 6 or sys.argv[1] != "compare":
        raise SystemExit(f"usage: python -m {__name__} compare CHALLENGE IN_PROCESS_DIR REMOTE_DIR PLANNER")
    sys.exit(_compare_main(sys.argv[2:]))

"""``dgn-routing launch``: start a whole network from one parameters file, and stop it.

``launch_ros`` has no wheels, so this is ours: it validates the parameters (a key that
does not exist, a router id or policy that does not resolve: an error before anything
starts), writes the effective parameters file, starts the policy node(s), the router
processes (``routers_per_process`` routers share one process's executor), the recorder
and the clock, relays the clock's status lines, and on Ctrl-C, ``--duration`` or the end
of the run stops every process it started (SIGTERM to each process group, SIGKILL after a
grace period), so nothing is left behind.

Several hosts: ``routers`` picks the routers this host runs, and ``routers_only`` makes
a worker host that starts nothing but those routers (the clock, policy, recorder and
trainer run on one main host). Discovery between hosts is ROS's (``ROS_STATIC_PEERS``
or the subnet range, one ``ROS_DOMAIN_ID``); docs/several-hosts.md says how.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..core.config import ConfigError
from .executor import executor_name
from .params import NetworkParams

__all__ = ["Launch", "launch"]

MAX_RESPAWNS = 10  # a process that keeps dying (a bad checkpoint, say) is not restarted forever


@dataclass
class Launch:
    params: NetworkParams
    workdir: Path
    procs: dict[str, subprocess.Popen] = field(default_factory=dict)
    lines: list[str] = field(default_factory=list)
    exited: set = field(default_factory=set)  # ended on their own with an error while the network ran
    killed: set = field(default_factory=set)  # did not stop within the grace period: SIGKILL
    commands: dict[str, tuple] = field(default_factory=dict)
    respawned: dict[str, int] = field(default_factory=dict)  # name -> restarts
    routers: dict[str, list[int]] = field(default_factory=dict)  # a router process's name -> its router ids

    def start(self, name: str, module: str, *args: str, echo: bool = False,
              again: tuple[str, ...] = (), stdin: bool = False) -> subprocess.Popen:
        """``again``: arguments added when the process is restarted (the recorder's ``--append``);
        ``stdin``: a pipe the launcher writes to (the clock's exit notices)."""
        self.commands[name] = (module, args, echo, again)
        log = open(self.workdir / f"{name}.log", "a")  # noqa: SIM115 - closed with the process
        cmd = [sys.executable, "-m", module, "--config", str(self.config), *args]
        # NumPy's BLAS (the policy's inference) on one thread unless told otherwise: every
        # core is another process's, and threads of its own only contend with them
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE if echo else log, stderr=log if echo else subprocess.STDOUT,
                                stdin=subprocess.PIPE if stdin else None, start_new_session=True,
                                env={"OPENBLAS_NUM_THREADS": "1", **os.environ}, text=True)
        proc._log = log  # type: ignore[attr-defined]
        self.procs[name] = proc
        if echo:
            threading.Thread(target=self._relay, args=(proc,), daemon=True).start()
        return proc

    def respawn(self, name: str) -> subprocess.Popen:
        """Start a dead process again with its own command (its log goes on in the same file)."""
        self.procs[name]._log.close()  # type: ignore[attr-defined]
        self.respawned[name] = self.respawned.get(name, 0) + 1
        module, args, echo, again = self.commands[name]
        proc = self.start(name, module, *args, *again, echo=echo)
        self.commands[name] = (module, args, echo, again)
        return proc

    def watch(self) -> None:
        """A dead router, policy, trainer or recorder is a fault the network survives: say
        so, with the last line it wrote, and with ``respawn`` start it again, unless it
        ended with status 2 (an error a restart would not mend: bad input, a recording it
        cannot write)."""
        for n, p in list(self.procs.items()):
            if p.poll() not in (None, 0) and n not in self.exited and n != "clock":
                again = (self.params.respawn and n in self.commands and p.returncode != 2
                         and self.respawned.get(n, 0) < MAX_RESPAWNS)
                if n in self.routers:
                    self.tell_clock(self.routers[n])
                said = self.last_line(n)
                print(f"dgn-routing launch: {n} exited with code {p.returncode}" + (f" ({said})" if said else "")
                      + "; the network goes on" + ("; restarting it" if again else "") + f" (logs in {self.workdir})",
                      file=sys.stderr, flush=True)
                if again:
                    self.respawn(n)
                else:
                    self.exited.add(n)

    def tell_clock(self, routers: list[int]) -> None:
        """Tell the clock (if this host runs it) that these routers' process exited: it takes
        them for gone at once, without waiting for their liveliness lease to lapse."""
        clock = self.procs.get("clock")
        if clock is None or clock.poll() is not None or clock.stdin is None:
            return
        try:
            clock.stdin.write(f"exited {','.join(map(str, routers))}\n")
            clock.stdin.flush()
        except (BrokenPipeError, OSError):
            pass

    def last_line(self, name: str) -> str:
        """The last line a process wrote to its log (its error, where it said one)."""
        try:
            lines = (self.workdir / f"{name}.log").read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return lines[-1].strip()[:300] if lines else ""

    def wait(self, running, on_started, duration: float | None, t0: float) -> None:
        """Call ``on_started(self)`` in a thread, then watch the processes while
        ``running()`` and ``duration`` seconds since ``t0`` have not passed."""
        if on_started is not None:
            threading.Thread(target=on_started, args=(self,), daemon=True).start()
        while running():
            if duration is not None and time.time() - t0 > duration:
                break
            self.watch()
            time.sleep(0.1)

    def _relay(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            self.lines.append(line.rstrip())
            print(line.rstrip(), flush=True)

    def stop(self, grace: float = 5.0) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.time() + grace
        for proc in self.procs.values():
            try:
                proc.wait(timeout=max(0.1, deadline - time.time()))
            except subprocess.TimeoutExpired:
                self.killed.add(next(n for n, p in self.procs.items() if p is proc))
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait()
        for proc in self.procs.values():
            proc._log.close()  # type: ignore[attr-defined]


def process_name(group: list[int]) -> str:
    """A router process's name from its routers: ``routers_0-4``, ``routers_2,4,10-13``."""
    runs: list[list[int]] = []
    for r in sorted(group):
        if runs and r == runs[-1][-1] + 1:
            runs[-1].append(r)
        else:
            runs.append([r])
    return "routers_" + ",".join(f"{x[0]}-{x[-1]}" if len(x) > 1 else f"{x[0]}" for x in runs)


def parse_routers(spec: str, n_routers: int) -> list[int]:
    """``"0-9,12,15-19"`` to sorted router ids, each checked against the topology."""
    ids: set[int] = set()
    for part in filter(None, (p.strip() for p in spec.split(","))):
        lo, _, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi or lo)
        except ValueError:
            raise ConfigError(f"routers {spec!r}: {part!r} is not an id or a range a-b") from None
        if not 0 <= a <= b < n_routers:
            raise ConfigError(f"routers {spec!r}: {part!r} is outside 0-{n_routers - 1}")
        ids.update(range(a, b + 1))
    if not ids:
        raise ConfigError(f"routers {spec!r}: no router ids")
    return sorted(ids)


def launch(params: NetworkParams, duration: float | None = None, workdir: Path | None = None,
           quiet: bool = False, on_started=None, routers: str | None = None,
           routers_only: bool = False) -> Launch:
    """Run the network until the clock's last tick, ``duration`` seconds, or Ctrl-C.
    ``on_started(run)`` is called (in another thread) once every process is started.
    ``routers``: the routers this host runs, e.g. ``"0-9,15"`` (default all);
    ``routers_only``: a worker host, which runs until its routers end on the clock's stop tick."""
    topo = params.validate()
    try:  # every process it starts inherits the choice: a bad one is said here, once
        executor_name()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if routers_only and routers is None:
        raise ConfigError("--routers-only needs --routers: the routers this host runs")
    routers = list(range(topo.n_routers)) if routers is None else parse_routers(routers, topo.n_routers)
    if params.record and not routers_only and Path(params.record).exists():  # (a respawned recorder goes on in it)
        raise ConfigError(f"record {params.record}: exists already (a recording is never overwritten)")
    workdir = Path(workdir or tempfile.mkdtemp(prefix="dgn_launch_"))
    workdir.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("ROS_LOG_DIR", str(workdir / "ros_logs"))
    if not params.keys_configured and not routers_only:  # signed end to end with no set-up step
        from ..protocol.authority import keygen

        folder = workdir / "keys"
        pairs = {n: (folder / f"{n}.key", folder / f"{n}.pub") for n in ("operator", "trainer")}
        made = all(f.is_file() for pair in pairs.values() for f in pair)  # a work folder used again: its keys
        keys = pairs if made else keygen(folder)
        operator, trainer = keys["operator"], keys["trainer"]
        params = params.with_(trust_weights=(str(trainer[1]),), trust_swaps=(str(operator[1]),),
                              trust_faults=(str(operator[1]),), trainer_key=str(trainer[0]),
                              operator_key=str(operator[0]))
        if not quiet:
            print(f"dgn-routing launch: {'keys' if made else 'new keys'} in {folder} (dgn-routing swap/fault --key "
                  f"{operator[0]})", flush=True)
    run = Launch(params, workdir)
    run.config = params.to_yaml(workdir / "network.yaml")
    t0 = time.time()
    try:
        if params.policy.startswith("dgn:") and not routers_only and not params.policy_colocated:
            for i in range(params.policy_nodes):  # its state folder: the latest weights survive a restart
                run.start(f"policy_{i}", "dgn_routing.ros.policy_node", "--name", f"dgn_policy_{i}",
                          "--state", str(workdir / "policy_state" / f"policy_{i}"), *(("--keeper",) if i == 0 else ()))
        groups = topo.router_groups(routers, params.routers_per_process, params.router_assignment)
        if not quiet:
            print(f"dgn-routing launch: {len(groups)} router process(es) ({params.router_assignment}): "
                  f"{' '.join(map(process_name, groups))}; {topo.links_between(groups)} of {topo.n_links} links "
                  "cross processes", flush=True)
        for group in groups:
            name = process_name(group)
            run.start(name, "dgn_routing.ros.router_node", "--routers", ",".join(map(str, group)))
            run.routers[name] = group
        if routers_only:  # a worker host: until its routers end on the stop tick
            run.wait(lambda: any(p.poll() is None for p in run.procs.values()), on_started, duration, t0)
            return run
        if params.trainer:
            run.start("trainer", "dgn_routing.ros.trainer_node", "--out",
                      str(params.trainer_out or workdir / "trainer"))
        if params.markers_hz > 0:  # the live view: its own process, so no router pays for it
            run.start("viz", "dgn_routing.ros.viz_node")
        if params.record:
            run.start("recorder", "dgn_routing.ros.recorder_node", "--out", str(params.record), again=("--append",))
        clock = run.start("clock", "dgn_routing.ros.clock_node", "--supervised", echo=not quiet, stdin=True)
        run.wait(lambda: clock.poll() is None, on_started, duration, t0)
        # the routers stop on the clock's stop tick; give them a moment, then stop the rest
        # (more for more processes: 20 tearing down DDS at once on 2 cores took over 8 s)
        end = time.time() + 3.0 + 0.3 * len(run.routers)
        while time.time() < end and any(p.poll() is None for n, p in run.procs.items() if n.startswith("routers")):
            time.sleep(0.05)
    except KeyboardInterrupt:
        print("dgn-routing launch: interrupted, stopping every process", file=sys.stderr)
    finally:
        run.stop()
    return run

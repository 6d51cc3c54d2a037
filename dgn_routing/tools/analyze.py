"""``dgn-routing analyze <bag>``: what a recorded run did, from the recording alone.

Reads a rosbag2 folder (MCAP, :mod:`dgn_routing.tools.bag`: no ROS install needed, every
complete chunk of a file whose recorder died included): the clock's ticks
(every injected packet), the routers' tick reports (every ended packet with its delay and
reason, blocked claims, the policy and version of each decision, fallbacks, decision
latency) and the policy responses/weights. Totals: ``injected = delivered + in_flight +
lost`` (by reason); for a partial record (a recorder that died, or was restarted) the
recorded tick range, its gaps, and the packets whose end fell into one. Writes a markdown
report and PNG plots with ``--out``.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

__all__ = ["read_recording", "analyze_recording", "write_analysis"]


def recorded_schema_version(msgtype: str, raw: bytes) -> int | None:
    """The schema version a message of ours was written with, read from its first field
    (every top-level message of dgn_routing_msgs starts with ``uint16 schema_version``, so
    this reads any release's messages); None for other packages' messages."""
    if not msgtype.startswith("dgn_routing_msgs/") or len(raw) < 6:
        return None
    return int.from_bytes(raw[4:6], "little" if raw[1] & 1 else "big")  # (after the CDR header)


def read_recording(bag: str | Path, files: list | None = None) -> dict[str, list]:
    """Decoded messages by topic name (the recorder's topics), in recording order: every
    complete message of every file of the folder, one that breaks off included
    (:func:`dgn_routing.tools.bag.read_messages`). ``files``, if given, gets one entry per file:
    its :class:`~dgn_routing.tools.bag.FileCoverage` and, per router, the first and last tick it
    reported there with their stamps."""
    from .bag import read_messages, schema_version, typestore

    bag = Path(bag)
    if not bag.is_dir():
        raise ValueError(f"{bag}: no such recording folder")
    store, this_version = typestore(), schema_version()
    out: dict[str, list] = defaultdict(list)
    coverage: list = []
    spans: dict[int, dict] = defaultdict(dict)  # file -> router -> [first tick, its stamp, last tick, its stamp]
    for i, topic, msgtype, stamp, raw in read_messages(bag, coverage):
        version = recorded_schema_version(msgtype, raw)
        if version is not None and version != this_version:  # another release's layout: not decoded as ours
            out["other_schema"].append(version)
            continue
        try:
            msg = store.deserialize_cdr(raw, msgtype)
        except Exception:  # noqa: BLE001 - the recorder keeps whatever was on the wire
            out["undecodable"].append(topic)
            continue
        if getattr(msg, "schema_version", None) != getattr(msg, "SCHEMA_VERSION", None):  # not ours to read
            out["undecodable"].append(topic)
            continue
        if msgtype.endswith("/TickReports"):  # a process's reports, sent together: one each
            ours = [r for r in msg.reports if r.schema_version == r.SCHEMA_VERSION]
            out[topic].extend(ours)
            for r in ours:
                if r.tick > 0:
                    span = spans[i].setdefault(int(r.router), [int(r.tick), stamp, 0, 0])
                    span[2:] = [int(r.tick), stamp]
            continue
        out[topic].append(msg)
    if files is not None:
        for i, cov in enumerate(coverage):
            rebuilt = any(Path(cov.path).parent.glob(Path(cov.path).name + ".broken*"))  # reindex kept the original
            files.append({"file": Path(cov.path).name, "complete": cov.complete, "rebuilt": rebuilt,
                          "messages": cov.messages, "problem": cov.problem, "routers": spans.get(i, {})})
    return out


def record_extent(files: list[dict], stop_recorded: bool) -> dict:
    """What the recording covers: its tick range, the gaps between its files (a recorder
    that died and was started again: from the first router's last report before it to
    the last router's first report after, since a new recorder hears each process only
    once DDS has matched it), whether it is partial and why."""
    spans = [f["routers"] for f in files if f["routers"]]
    gaps = []
    for a, b in zip(spans, spans[1:]):  # each later file is a restarted recorder: a gap in time
        missed = [min(s[2] for s in a.values()) + 1, max(s[0] for s in b.values()) - 1]
        gaps.append({"ticks": missed if missed[0] <= missed[1] else None,  # (free-running routers' ticks overlap)
                     "seconds": round((max(s[1] for s in b.values()) - min(s[3] for s in a.values())) / 1e9, 3)})
    why = [f"{f['file']} {f['problem']}" for f in files if not f["complete"]]
    why += [f"{f['file']} was rebuilt from its complete chunks (its recorder died)" for f in files if f["rebuilt"]]
    if gaps:
        why.append("the recorder was restarted: no whole record of " + ", ".join(
            (f"ticks {g['ticks'][0]}-{g['ticks'][1]}" if g["ticks"] else "a moment") + f" ({g['seconds']} s)"
            for g in gaps))
    ended_badly = bool(files) and (not files[-1]["complete"] or files[-1]["rebuilt"])
    if not stop_recorded and ended_badly:  # (a run stopped by time or Ctrl-C has no stop tick either)
        why.append("the record stops before the run's last tick (no stop tick recorded)")
    ticks = [min(s[0] for s in spans[0].values()), max(s[2] for sp in spans for s in sp.values())] if spans else \
        [None, None]
    return {"partial": bool(why), "why": why, "gaps": gaps, "ticks": ticks,
            "files": [{k: v for k, v in f.items() if k != "routers"} for f in files]}


def analyze_recording(bag: str | Path, repair: bool = True) -> dict:
    """Totals of a recorded run. A recording whose recorder died (a file that breaks off,
    no metadata) is read to its last complete chunk, and with ``repair`` rebuilt in place
    as ``dgn-routing reindex`` does; ``totals["record"]`` says what it covers."""
    from .bag import needs_reindex, reindex

    files: list[dict] = []
    msgs = read_recording(bag, files)
    if msgs.get("other_schema") and not msgs.get("/dgn/reports"):
        from .bag import schema_version

        raise ValueError(f"{bag}: recorded with message schema version "
                         f"{', '.join(map(str, sorted(set(msgs['other_schema']))))}; this dgn_routing reads version "
                         f"{schema_version()}: analyse it with the release that recorded it (the recording is left as "
                         "it is)")
    repaired = ""
    if repair and needs_reindex(Path(bag), [f["complete"] for f in files]):
        try:
            reindex(Path(bag))
            repaired = "rebuilt in place (metadata, files that broke off)"
        except (OSError, ValueError) as exc:
            repaired = f"read as it is, not rebuilt: {exc}"
    record = record_extent(files, any(m.stop for m in msgs.get("/dgn/tick", [])))
    record["repaired"] = repaired
    ticks = [m for m in msgs.get("/dgn/tick", []) if not m.stop]
    n = max((r.router for r in msgs.get("/dgn/reports", [])), default=-1)
    # reports from routers that reported tick 0 (connected) are the network's; anything else on the topic is not
    routers = {int(r.router) for r in msgs.get("/dgn/reports", []) if r.tick == 0} or set(range(n + 1))
    reports = [m for m in msgs.get("/dgn/reports", []) if m.tick > 0 and int(m.router) in routers]
    injected = {int(p.pid): p for m in ticks for p in m.injected}
    ended = [e for r in reports for e in r.ended]
    ended_pids = {int(e.pid) for e in ended}
    # a recorded packet with no recorded end whose slot a later packet took ended while
    # nothing was recorded (a gap); the others were in flight when the record stopped
    latest_in_slot: dict[int, int] = {}
    for p in [*injected.values(), *ended]:
        latest_in_slot[int(p.slot)] = max(latest_in_slot.get(int(p.slot), -1), int(p.pid))
    open_pids = [pid for pid in injected if pid not in ended_pids]
    # (only across a gap: a whole record saw every end, and poisson traffic reuses slots out of order)
    ended_unrecorded = sum(1 for pid in open_pids if latest_in_slot[int(injected[pid].slot)] > pid) \
        if record["gaps"] else 0
    delivered = [e for e in ended if e.reason == "delivered"]
    lost = Counter(e.reason for e in ended if e.reason != "delivered")
    last_tick = max((r.tick for r in reports), default=0)
    delays = np.array([e.delay for e in delivered], float)
    per_tick = np.bincount([e.tick for e in delivered], minlength=last_tick + 1)[1:] if last_tick else np.zeros(0)
    versions = Counter()
    for r in reports:
        if r.decisions:
            versions[f"{r.policy_name} v{r.policy_version}" + (" (fallback)" if r.fallback else "")] += r.decisions
    first_of = {}
    for r in sorted(reports, key=lambda r: r.tick):
        if r.decisions and not r.fallback:
            key = f"{r.policy_name} v{r.policy_version}"
            first_of.setdefault(key, int(r.tick))
    policy_timeline = sorted(({"policy": k, "first_tick": v} for k, v in first_of.items()),
                             key=lambda x: x["first_tick"])
    lat = np.array([r.latency_ms for r in reports if r.decisions and not r.fallback and r.latency_ms > 0])
    first = record["ticks"][0] or 1
    gap_ticks = sum(g["ticks"][1] - g["ticks"][0] + 1 for g in record["gaps"] if g["ticks"])
    recorded_ticks = last_tick - first + 1 - gap_ticks if last_tick else 0
    unknown_ended = sum(1 for e in ended if int(e.pid) not in injected)
    # a packet ends once: more than one recorded end is a fault of the run, named here
    ends_of = defaultdict(list)
    for r in reports:
        for e in r.ended:
            ends_of[int(e.pid)].append(f"{e.reason} at router {int(r.router)} tick {int(r.tick)}")
    ended_twice = {pid: where for pid, where in sorted(ends_of.items()) if len(where) > 1}
    little = _little(reports, ended, len(routers))
    timeline = _timeline(ended, msgs.get("/dgn/faults", []), last_tick)
    link_load: dict[int, list[float]] = defaultdict(list)
    for r in reports:
        for link, load in zip(r.links, r.loads):
            link_load[int(link)].append(float(load))
    totals = {
        "ticks": int(last_tick),
        "injected": len(injected),
        "delivered": len(delivered),
        "lost": dict(lost),
        # injected + unaccounted = delivered + lost + in_flight + ended_unrecorded
        "in_flight": len(open_pids) - ended_unrecorded,
        "ended_unrecorded": ended_unrecorded,  # ended in a gap of the record
        "unaccounted": unknown_ended,  # ended, injected while nothing was recorded
        "ended_twice": ended_twice,  # pid -> its recorded ends, for every packet that ended more than once
        "little": little,  # packets really in the network, and Little's law's lambda * W
        "record": record,
        "mean_delay": float(delays.mean()) if delays.size else float("nan"),
        "throughput": len(delivered) / recorded_ticks if recorded_ticks else 0.0,  # per recorded tick
        "blocked": int(sum(len(r.blocked) for r in reports)),
        "fallback_decisions": int(sum(r.decisions for r in reports if r.fallback)),
        "decisions_by_policy": dict(versions),
        "policy_timeline": policy_timeline,
        "timeline": timeline,
        "decision_latency_ms": {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                                "p99": float(np.percentile(lat, 99)) if lat.size else None},
        "undecodable_messages": len(msgs.get("undecodable", [])),
        "other_schema_messages": len(msgs.get("other_schema", [])),  # another release's messages, not read
        # arrivals the traffic source could not admit (poisson traffic, every slot in use): never injected
        "refused_at_entry": int(sum(f.count for f in msgs.get("/dgn/faults", []) if f.kind == "overload")),
        "link_load_mean": {str(k): round(float(np.mean(v)), 4) for k, v in sorted(link_load.items())},
        # each distinct broadcast once (a policy node re-broadcasts the weights it accepts)
        "weights_broadcasts": [{"name": n, "version": v} for n, v in
                               dict.fromkeys((w.name, int(w.version)) for w in msgs.get("/dgn/weights", []))],
    }
    return {"totals": totals, "delivered": delivered, "per_tick": per_tick, "delays": delays,
            "markers": msgs.get("/dgn/markers", [])}


def _little(reports, ended, n_routers: int) -> dict:
    """How many packets are in the network, two ways: ``in_network_mean``, the packets the
    routers hold after each tick (at them or heading to them), summed over the routers and
    averaged over the ticks every router reported; and Little's law, ``ended_per_tick``
    (lambda) times ``mean_sojourn_ticks`` (W, injection to end). In lockstep a replacement
    enters the tick after its packet ends, so the mean is ``packets`` less the ends a tick; a
    free-running replacement enters at its source router's next tick after the clock hears of
    the end, later still."""
    held: dict[int, int] = defaultdict(int)
    seen: dict[int, int] = defaultdict(int)
    for r in reports:
        held[int(r.tick)] += len(r.holding)
        seen[int(r.tick)] += 1
    full = [t for t in held if seen[t] == n_routers]
    ticks = (max(full) - min(full) + 1) if full else 0
    in_window = [e for e in ended if full and min(full) <= e.tick <= max(full)]
    rate = len(in_window) / ticks if ticks else 0.0
    sojourn = float(np.mean([e.tick - e.injected_at for e in in_window])) if in_window else 0.0
    return {"in_network_mean": float(np.mean([held[t] for t in full])) if full else 0.0,
            "ended_per_tick": rate, "mean_sojourn_ticks": sojourn, "lambda_times_w": rate * sojourn,
            "ticks": len(full)}


def _timeline(ended: list, faults: list, last_tick: int) -> dict:
    """Deliveries and losses by reason per window of ticks (about 50 windows in a run), and
    every fault event with its tick: whether and when a network recovered, at a glance."""
    window = max(1, -(-last_tick // 50)) if last_tick else 1
    rows: dict[int, dict] = {}
    for start in range(1, last_tick + 1, window):
        rows[start] = {"tick": start, "delivered": 0, "lost": {}}
    for e in ended:
        row = rows.get(1 + (int(e.tick) - 1) // window * window)
        if row is None:
            continue
        if e.reason == "delivered":
            row["delivered"] += 1
        else:
            row["lost"][e.reason] = row["lost"].get(e.reason, 0) + 1
    events = [{"tick": int(f.tick), "kind": f.kind, "router": int(f.router), "link": int(f.link), "reason": f.reason}
              for f in faults if f.kind != "overload"]
    return {"window": window, "windows": list(rows.values()), "faults": events}


def write_analysis(result: dict, out_stem: Path, title: str = "Recorded run") -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result["totals"]
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 3, figsize=(16, 3.8))
    per_tick = result["per_tick"]
    if per_tick.size:
        w = max(1, per_tick.size // 50)
        smooth = np.convolve(per_tick, np.ones(w) / w, mode="valid")
        axes[0].plot(np.arange(smooth.size) + w, smooth)
        for g in t["record"]["gaps"]:
            if g["ticks"]:
                axes[0].axvspan(g["ticks"][0], g["ticks"][1], color="0.85", label="not recorded")
        for ev in t["timeline"]["faults"]:
            if ev["kind"] in ("router_down", "router_up", "link_down", "link_up"):
                axes[0].axvline(ev["tick"], color="k" if ev["kind"].endswith("down") else "g", ls=":", lw=1)
                axes[0].text(ev["tick"], axes[0].get_ylim()[1] * 0.85,
                             f"{ev['kind']} {ev['router'] if ev['router'] >= 0 else ev['link']}", fontsize=6)
        for ev in t["policy_timeline"][1:]:
            axes[0].axvline(ev["first_tick"], color="r", ls="--", lw=1)
            axes[0].text(ev["first_tick"], axes[0].get_ylim()[1] * 0.95, ev["policy"], color="r", fontsize=7)
    axes[0].set_xlabel("tick")
    axes[0].set_ylabel(f"delivered per tick (mean of {max(1, per_tick.size // 50)})")
    if result["delays"].size:
        axes[1].hist(result["delays"], bins=40)
    axes[1].set_xlabel("delay (ticks)")
    axes[1].set_ylabel("packets")
    loads = t["link_load_mean"]
    if loads:
        axes[2].bar(range(len(loads)), list(loads.values()))
        axes[2].set_xticks(range(len(loads)), list(loads), fontsize=6)
    axes[2].set_xlabel("link")
    axes[2].set_ylabel("mean load / capacity")
    fig.suptitle(title)
    fig.tight_layout()
    png = out_stem.with_suffix(".png")
    fig.savefig(png, dpi=100)
    plt.close(fig)
    lines = [f"# {title}", "", "| quantity | value |", "|---|---|"]
    for key in ("ticks", "injected", "delivered", "in_flight", "lost", "ended_unrecorded", "unaccounted", "mean_delay",
                "throughput", "blocked", "fallback_decisions", "decision_latency_ms"):
        v = t[key]
        lines.append(f"| {key} | {v:.3f} |" if isinstance(v, float) else f"| {key} | {v} |")
    lines.append(f"| ended_twice | {len(t['ended_twice'])} |")
    lit = t["little"]
    lines.append(f"| packets in the network (held after a tick / Little's lambda*W) | {lit['in_network_mean']:.2f} / "
                 f"{lit['lambda_times_w']:.2f} |")
    rec = t["record"]
    if rec["partial"]:
        lines += ["", f"**Partial record** (ticks {rec['ticks'][0]}-{rec['ticks'][1]} recorded): "
                  + "; ".join(rec["why"]) + (f". {rec['repaired']}." if rec["repaired"] else ".")]
    lines += ["", "Decisions by policy version:", ""] + [f"- {k}: {v}" for k, v in t["decisions_by_policy"].items()]
    lines += ["", f"![throughput and delays]({png.name})", ""]
    from .animation import write_analysis_animation

    gif = write_analysis_animation(result["markers"], out_stem.with_suffix(".gif"))
    if gif is not None:
        lines += [f"![the run, from its recorded /dgn/markers ({gif[1]} frames)]({gif[0].name})", ""]
    md = out_stem.with_suffix(".md")
    md.write_text("\n".join(lines) + "\n")
    js = out_stem.with_suffix(".json")
    js.write_text(json.dumps(t, indent=2) + "\n")
    return [md, png, js] + ([gif[0]] if gif is not None else [])

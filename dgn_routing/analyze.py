"""``dgn-routing analyze <bag>``: what a recorded run did, from the recording alone.

Reads a rosbag2 folder (MCAP) with ``rosbags`` (no ROS install needed): the clock's ticks
(every injected packet), the routers' tick reports (every ended packet with its delay and
reason, blocked claims, the policy and version of each decision, fallbacks, decision
latency) and the policy responses/weights. Totals: ``injected = delivered + in_flight +
lost`` (by reason). Writes a markdown report and PNG plots with ``--out``.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

__all__ = ["read_recording", "analyze_recording", "write_analysis"]


def read_recording(bag: str | Path) -> dict[str, list]:
    """Decoded messages by topic name (the recorder's topics), in recording order."""
    from rosbags.rosbag2 import Reader

    from .ros.recorder_node import typestore

    bag = Path(bag)
    if not (bag / "metadata.yaml").is_file():
        raise ValueError(f"{bag}: not a rosbag2 folder (no metadata.yaml)")
    store = typestore()
    out: dict[str, list] = defaultdict(list)
    with Reader(bag) as reader:
        for conn, _stamp, raw in reader.messages():
            try:
                msg = store.deserialize_cdr(raw, conn.msgtype)
            except Exception:  # noqa: BLE001 - the recorder keeps whatever was on the wire
                out["undecodable"].append(conn.topic)
                continue
            if getattr(msg, "schema_version", None) != getattr(msg, "SCHEMA_VERSION", None):  # not ours to read
                out["undecodable"].append(conn.topic)
                continue
            if conn.msgtype.endswith("/TickReports"):  # a process's reports, sent together: one each
                out[conn.topic].extend(r for r in msg.reports if r.schema_version == r.SCHEMA_VERSION)
                continue
            out[conn.topic].append(msg)
    return out


def analyze_recording(bag: str | Path) -> dict:
    msgs = read_recording(bag)
    ticks = [m for m in msgs.get("/dgn/tick", []) if not m.stop]
    n = max((r.router for r in msgs.get("/dgn/reports", [])), default=-1)
    # reports from routers that reported tick 0 (connected) are the network's; anything else on the topic is not
    routers = {int(r.router) for r in msgs.get("/dgn/reports", []) if r.tick == 0} or set(range(n + 1))
    reports = [m for m in msgs.get("/dgn/reports", []) if m.tick > 0 and int(m.router) in routers]
    injected = {int(p.pid): p for m in ticks for p in m.injected}
    ended = [e for r in reports for e in r.ended]
    delivered = [e for e in ended if e.reason == "delivered"]
    lost = Counter(e.reason for e in ended if e.reason != "delivered")
    last_tick = max((r.tick for r in reports), default=0)
    delays = np.array([e.delay for e in delivered], float)
    per_tick = np.bincount([e.tick for e in delivered], minlength=last_tick + 1)[1:] if last_tick else np.zeros(0)
    versions = Counter()
    timeline = []
    for r in reports:
        if r.decisions:
            versions[f"{r.policy_name} v{r.policy_version}" + (" (fallback)" if r.fallback else "")] += r.decisions
    first_of = {}
    for r in sorted(reports, key=lambda r: r.tick):
        if r.decisions and not r.fallback:
            key = f"{r.policy_name} v{r.policy_version}"
            first_of.setdefault(key, int(r.tick))
    timeline = sorted(({"policy": k, "first_tick": v} for k, v in first_of.items()), key=lambda x: x["first_tick"])
    lat = np.array([r.latency_ms for r in reports if r.decisions and not r.fallback and r.latency_ms > 0])
    unknown_ended = sum(1 for e in ended if int(e.pid) not in injected)
    link_load: dict[int, list[float]] = defaultdict(list)
    for r in reports:
        for link, load in zip(r.links, r.loads):
            link_load[int(link)].append(float(load))
    totals = {
        "ticks": int(last_tick),
        "injected": len(injected),
        "delivered": len(delivered),
        "lost": dict(lost),
        "in_flight": len(injected) - len(ended),
        "unaccounted": unknown_ended,
        "mean_delay": float(delays.mean()) if delays.size else float("nan"),
        "throughput": len(delivered) / last_tick if last_tick else 0.0,
        "blocked": int(sum(len(r.blocked) for r in reports)),
        "fallback_decisions": int(sum(r.decisions for r in reports if r.fallback)),
        "decisions_by_policy": dict(versions),
        "policy_timeline": timeline,
        "decision_latency_ms": {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                                "p99": float(np.percentile(lat, 99)) if lat.size else None},
        "undecodable_messages": len(msgs.get("undecodable", [])),
        # arrivals the traffic source could not admit (poisson traffic, every slot in use): never injected
        "refused_at_entry": int(sum(f.count for f in msgs.get("/dgn/faults", []) if f.kind == "overload")),
        "link_load_mean": {str(k): round(float(np.mean(v)), 4) for k, v in sorted(link_load.items())},
        # each distinct broadcast once (a policy node re-broadcasts the weights it accepts)
        "weights_broadcasts": [{"name": n, "version": v} for n, v in
                               dict.fromkeys((w.name, int(w.version)) for w in msgs.get("/dgn/weights", []))],
    }
    return {"totals": totals, "delivered": delivered, "per_tick": per_tick, "delays": delays}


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
    for key in ("ticks", "injected", "delivered", "in_flight", "lost", "unaccounted", "mean_delay", "throughput",
                "blocked", "fallback_decisions", "decision_latency_ms"):
        v = t[key]
        lines.append(f"| {key} | {v:.3f} |" if isinstance(v, float) else f"| {key} | {v} |")
    lines += ["", "Decisions by policy version:", ""] + [f"- {k}: {v}" for k, v in t["decisions_by_policy"].items()]
    lines += ["", f"![throughput and delays]({png.name})", ""]
    md = out_stem.with_suffix(".md")
    md.write_text("\n".join(lines) + "\n")
    js = out_stem.with_suffix(".json")
    js.write_text(json.dumps(t, indent=2) + "\n")
    return [md, png, js]

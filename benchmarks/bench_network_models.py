"""The emulated link models against the real kernel stack, run by hand (root, Linux; not in CI):

    python benchmarks/bench_network_models.py [--loss 0 1 5 10 20] [--duration 5] [--runs 3]
                                              [--protocol tcp|udp] [--out DIR]

For each kernel loss (percent, each direction of every agent's link), the paper's scenario in
realtime:

1. **real**: across network namespaces (network.namespaces = true, network.loss), the emulated
   links perfect: each class's ages on arrival and the share of the messages sent that never
   came (calibrate.measured_ages: a command never sent, for a measurement its agent skipped,
   is not lost), as measured, the median of --runs runs (each run's are kept, as ``runs``:
   one run moves by more than 30 %);
2. **lossy**: the emulated lossy model (latency = the real run's median age, dropout = the
   loss), without namespaces: its ages and losses from its schedule, the fates its receivers
   apply (calibrate.model_ages: the median over calibrate.STREAMS seeds, about as many as
   the real runs' agents times runs);
3. **reliable**: the reliable model swarm calibrate fits to those runs
   (swarm.apps.calibrate.fit).

and the run's min d_i for each. Prints a table, writes results.json and a figure (per class,
the ages' p50 and p99 against the loss) in --out (default benchmarks/results/network-models,
or network-models-udp).

With ``--protocol udp`` the real runs carry their data as datagrams (network.protocol), which
the lossy model describes: it is the only model compared (swarm calibrate fits TCP's).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm import config, engines  # noqa: E402
from swarm.apps import calibrate  # noqa: E402

CLASSES = ("sense", "command")
#: The keys of a [links.<class>] table the models compared set (a reliable one's own too).
TABLE_KEYS = ("model", "latency", "dropout", *calibrate.RELIABLE_KEYS)


def realtime(cfg: dict, duration: float, out: Path) -> dict:
    run = copy.deepcopy(cfg)
    run["run"].update(mode="realtime", duration=duration)
    outcome = engines.get("processes").run(config.validate(run), out)
    if outcome.code:
        raise SystemExit(f"a run failed: {outcome.failure}")
    return outcome.summary


def real_ages(summaries: list[dict]) -> dict:
    """Per class: the runs' median of the agents' median p50 and p99 of the ages on arrival
    and of the share lost of what was sent (calibrate.measured_ages); ``runs``: each run's."""
    out = {}
    for cls in CLASSES:
        runs = [calibrate.measured_ages(summary, cls) for summary in summaries]
        runs = [{q: run[q] for q in ("p50", "p99", "missing")} for run in runs]
        out[cls] = {q: float(np.median([r[q] for r in runs])) for q in ("p50", "p99", "missing")}
        out[cls]["runs"] = runs
    return out


def emulated(cfg: dict, tables: dict) -> dict:
    run = copy.deepcopy(cfg)
    run["network"] = {"namespaces": False, "loss": 0.0, "rate": 0.0, "delay": 0.0,
                      "jitter": 0.0}
    for cls, table in tables.items():
        # (a queue of None is no bound: the key left out)
        run["links"][cls].update({k: v for k, v in table.items()
                                  if k in TABLE_KEYS and v is not None})
    return config.validate(run)



def within_30(real: dict, model: dict, dt: float) -> dict:
    """Per class and quantile (p50, p99): whether the model's age is within 30 % of the real
    one, both counted in the emulator's resolution (an age under a tick is a tick)."""
    return {cls: {q: bool(abs(max(model[cls][q], dt) / max(real[cls][q], dt) - 1) <= 0.3)
                  for q in ("p50", "p99")} for cls in model}


def min_d(summary: dict) -> float:
    return min(summary["min_d"].values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--loss", type=float, nargs="+", default=[0, 1, 5, 10, 20])
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--runs", type=int, default=3, help="real runs per loss (median taken)")
    ap.add_argument("--protocol", choices=("tcp", "udp"), default="tcp")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    udp = args.protocol == "udp"
    if args.out is None:
        args.out = ROOT / "benchmarks/results" / ("network-models-udp" if udp
                                                  else "network-models")
    args.out.mkdir(parents=True, exist_ok=True)
    paper = config.load(ROOT / "configs" / "paper.toml")
    n = int(args.duration / paper["run"]["control_dt"])
    dt = paper["run"]["dt"]
    period = max(1, round(paper["run"]["control_dt"] / dt))
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-network-models-") as tmp:
        for pct in args.loss:
            loss = pct / 100
            real_cfg = config.load(ROOT / "configs" / "paper.toml",
                                   ["run.mode=realtime", "network.namespaces=true",
                                    f"network.loss={loss}", f"network.protocol={args.protocol}"])
            reals = [realtime(real_cfg, args.duration, Path(tmp) / f"real-{pct}-{k}")
                     for k in range(args.runs)]
            measured = real_ages(reals)
            fitted = {} if udp else calibrate.fit(real_cfg, reals)
            lossy_tables = {cls: {"model": "lossy", "latency": round(measured[cls]["p50"], 4),
                                  "dropout": loss} for cls in CLASSES}
            reliable_tables = {cls: {k: fitted[cls][k] for k in TABLE_KEYS}
                               for cls in CLASSES if cls in fitted}
            mins = [min_d(r) for r in reals]
            lates = [r.get("late_ticks_fraction") for r in reals]
            row = {"loss": pct, "real": {"ages": measured, "min_d": float(np.median(mins)),
                                         "min_d_runs": mins,
                                         # absent unless every run said it
                                         "late": None if None in lates
                                         else float(np.median(lates))}}
            models = [("lossy", lossy_tables)] + ([] if udp else [("reliable", reliable_tables)])
            for name, tables in models:
                s = realtime(emulated(paper, tables), args.duration, Path(tmp) / f"{name}-{pct}")
                row[name] = {"ages": {cls: calibrate.model_ages(t, dt, period, n)
                                      for cls, t in tables.items()},
                             "tables": tables, "min_d": min_d(s),
                             "late": s.get("late_ticks_fraction")}
            best = "lossy" if udp else "reliable"
            row[best]["within_30"] = within_30(measured, row[best]["ages"], dt)
            rows.append(row)
            _print(row)
    (args.out / "results.json").write_text(json.dumps(rows, indent=2))
    _figure(rows, args.out / "network-models.png", args.protocol)
    print(f"results: {args.out / 'results.json'}  figure: {args.out / 'network-models.png'}")


def _p99s(runs: list[dict]) -> str:
    return ", ".join(f"{run['p99'] * 1e3:.1f}" for run in runs)


def _print(row: dict) -> None:
    for name in ("real", "lossy", "reliable"):
        if name not in row:
            continue
        r = row[name]
        ages = "  ".join(f"{cls} p50 {a['p50'] * 1e3:7.2f} ms p99 {a['p99'] * 1e3:7.2f} ms "
                         + (f"(runs {_p99s(a['runs'])}) " if "runs" in a else "")
                         + f"lost {100 * a['missing']:4.1f} %" for cls, a in r["ages"].items())
        late = "" if r["late"] is None else f"  late {100 * r['late']:.1f} %"
        near = "".join(f"  {cls} {q} {'within' if ok else 'not within'} 30 %"
                       for cls, qs in r.get("within_30", {}).items() for q, ok in qs.items())
        print(f"loss {row['loss']:4g} %  {name:8s}  {ages}  min d {r['min_d']:.3f}{late}{near}",
              flush=True)


def _figure(rows: list[dict], path: Path, protocol: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CLASSES) + 1, figsize=(14, 4))
    losses = [r["loss"] for r in rows]
    styles = {"real": ("k", "o"), "lossy": ("tab:blue", "s"), "reliable": ("tab:red", "^")}
    for name, (color, marker) in styles.items():
        for cls, line in zip(CLASSES, ("-", ":")):
            if name in rows[0]:
                axes[-1].plot(losses, [100 * r[name]["ages"].get(cls, {}).get("missing", np.nan)
                                       for r in rows], line, color=color, marker=marker,
                              label=f"{name} {cls}")
    axes[-1].set_title("messages lost (of those sent)")
    axes[-1].set_xlabel("kernel loss per direction [%]")
    axes[-1].set_ylabel("lost [%]")
    axes[-1].grid(True, alpha=0.3)
    axes[-1].legend(fontsize=8)
    for ax, cls in zip(axes, CLASSES):
        for name, (color, marker) in styles.items():
            if name not in rows[0]:
                continue
            for q, line in (("p50", "-"), ("p99", "--")):
                ys = [max(r[name]["ages"].get(cls, {}).get(q, np.nan) * 1e3, 1e-2)
                      for r in rows]
                ax.plot(losses, ys, line, color=color, marker=marker,
                        label=f"{name} {q}" + (" (median of runs)" if name == "real" else ""))
                for r in rows:  # each real run's, around the median
                    for run in r[name]["ages"].get(cls, {}).get("runs", []):
                        ax.plot(r["loss"], max(run[q] * 1e3, 1e-2), ".", color=color,
                                alpha=0.4)
        ax.set_yscale("log")
        ax.set_title(f"{cls} messages: age on arrival")
        ax.set_xlabel("kernel loss per direction [%]")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("age [ms]")
    axes[-2].legend(fontsize=8, loc="lower right")
    fig.suptitle(f"paper scenario, realtime: the real stack ({protocol.upper()}) against the "
                 f"emulated models")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()

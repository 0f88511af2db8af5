"""The benchmarks' work that runs in a process of its own: `python -m bench.child JOB RESULT ARGS...`
does JOB and writes what it measured, with the process's peak resident memory (`peak_rss`, bytes),
as JSON to the file RESULT. `bench.timing.in_child` starts it and reads RESULT.

    preprocess ARGS...        a preprocess run, ARGS as `mtrvp preprocess` takes them (bench.preprocess,
                              bench.scale): its seconds, frames read and outputs written
    load CACHE ENCODER,...    the cache's training split loaded with these encoders (bench.train)
    import                    the dataset's modules imported, nothing loaded: what torch, zarr and
                              pyarrow cost (bench.train)
    train CONFIG              a training run of CONFIG, a TrainConfig as JSON, e.g. under torchrun
                              (bench.gpu): its summary
    score CACHE RUN OUT DEVICE  `score` of RUN's val predictions into OUT, in a process that trained
                              nothing (bench.gpu, bench.scale): its seconds
    submit CACHE RUN OUT DATA DEVICE  `submit` of RUN to the file OUT, the listed frames read from
                              DATA's side file (bench.scale): its seconds and frames

A job imports what it needs when it runs (this module imports only json and sys), so that a fresh
process's peak is its job's.
"""

from __future__ import annotations

import json
import sys


def peak_rss() -> int:
    """This process's peak resident bytes, its VmHWM. Not getrusage's ru_maxrss, which a child keeps
    from its parent over exec: under `mtrvp bench`, whose process had grown to 5 GB, a load that
    peaks at 3.1 GB reported 5.3."""
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmHWM"))


def _preprocess(*args: str) -> dict:
    from common.options import parse_config
    from pipeline.preprocess import PreprocessConfig, preprocess

    summary = preprocess(parse_config(PreprocessConfig, list(args), "python -m bench.child preprocess", __doc__),
                         progress=False)
    return {key: summary[key] for key in ("seconds", "frames_read", "outputs_written", "outputs_up_to_date")}


def _load(cache: str, encoders: str) -> dict:
    from features.dataset import load_split

    data = load_split(cache, "training", encoders.split(","))
    return {"frames": len(data), "nbytes": data.nbytes()}


def _import() -> dict:
    import features.dataset  # noqa: F401 (the import is the job)

    return {}


def _train(config: str) -> dict | None:
    from model.train import TrainConfig, train

    return train(TrainConfig(**json.loads(config)))


def _score(cache: str, run: str, out: str, device: str) -> dict:
    import time

    from model.score import ScoreConfig, score

    started = time.perf_counter()
    score(ScoreConfig(cache=cache, run=run, out=out, device=device, report=False))
    return {"seconds": time.perf_counter() - started}


def _submit(cache: str, run: str, out: str, data: str, device: str) -> dict:
    import time

    from model.submission import SubmitConfig, submit

    started = time.perf_counter()
    summary = submit(SubmitConfig(cache=cache, run=run, out=out, data=data, method_name="scale-rehearsal",
                                  account="bench@example.com", device=device))
    return {"seconds": time.perf_counter() - started, "frames": summary["frames"]}


JOBS = {"preprocess": _preprocess, "load": _load, "import": _import, "train": _train, "score": _score,
        "submit": _submit}


def run_job(job: str, result: str, *args: str) -> None:
    figures = JOBS[job](*args)
    if figures is not None:  # None: a torchrun process other than rank 0, which has nothing to report
        with open(result, "w") as f:
            json.dump({**figures, "peak_rss": peak_rss()}, f)


if __name__ == "__main__":
    run_job(*sys.argv[1:])

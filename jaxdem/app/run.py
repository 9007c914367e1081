"""Run any experiment from a validated config: dispatch, signals, the result file, the summary."""
from __future__ import annotations

import json
import platform
import subprocess
import time
from importlib.metadata import version
from pathlib import Path

import jax

from jaxdem.app.explicit import run_explicit
from jaxdem.app.lab import run_lab
from jaxdem.engine.runner import RunInterrupted, SimulationError, catch_signals
from jaxdem.io.checkpoint import CheckpointError, default_checkpoint_path
from jaxdem.io.config import dump_toml, load_config
from jaxdem.io.output import json_safe, write_result


def source_revision() -> dict:
    """The git commit of the code that runs and whether its tracked files (the results under
    ``experiments/results`` left out) differ from it
    (``{"commit": None, "dirty": None}`` outside a git checkout)."""
    root = Path(__file__).resolve().parents[2]

    def git(*args):
        return subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                              check=True).stdout.strip()
    try:
        commit = git("rev-parse", "HEAD")
        # the result files under experiments/results are outputs: rewriting them (a rerun of the
        # tables) does not make the code that writes them differ from its commit
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)experiments/results"))
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": dirty}


def versions() -> dict:
    """Versions of the software stack, the device and the code's commit, recorded in every output."""
    return {"jaxdem": version("jaxdem"), "jax": jax.__version__, "jaxlib": version("jaxlib"),
            "jax_md": version("jax-md"), "python": platform.python_version(),
            "device": str(jax.devices()[0].device_kind), "platform": jax.default_backend(),
            "machine": platform.machine(), **source_revision()}


def run(cfg: dict | str | Path, out: str | Path | None = None, overrides=(), *, resume=None,
        checkpoint: str | Path | None = None) -> dict:
    """Run any experiment from a validated config (or a path), write the HDF5, return the summary.

    Args:
        out: result file (written atomically); None = nothing written.
        resume: continue an interrupted run (explicit scene, lab protocol or ensemble) from a
            checkpoint: a path, or True for the default checkpoint beside ``out``
            (``<out>.ckpt.h5``). It must have been written for this config (only
            :data:`jaxdem.io.checkpoint.RESUME_MAY_CHANGE` may differ).
        checkpoint: where the run writes its checkpoints (default ``<out>.ckpt.h5``;
            removed once the run completes).

    SIGINT/SIGTERM during the run stop it at the next chunk boundary: a checkpoint and a
    partial result (summary ``"complete": false, "interrupted": true``) are written and
    :class:`jaxdem.engine.runner.RunInterrupted` is raised. A runtime guard raises
    :class:`jaxdem.engine.SimulationError` after writing the last good state as a
    checkpoint and a partial result (``"complete": false``). Completed runs have
    ``"complete": true``.
    """
    if not isinstance(cfg, dict):
        cfg = load_config(cfg, overrides)
    ckpt = Path(checkpoint) if checkpoint is not None else (default_checkpoint_path(out) if out is not None else None)
    if resume is True or resume == "":
        if ckpt is None:
            raise CheckpointError("resume needs a checkpoint path (or an output path to find it beside)")
        resume = ckpt
    if resume is not None and not Path(resume).exists():
        raise CheckpointError(f"checkpoint {resume} does not exist")
    t0 = time.perf_counter()
    # taken at the start: the code that runs is the checkout as it is now, not as it may be when the run ends
    stack = versions()
    # 64-bit JAX for a float64 config, for this run only (no process-wide switch)
    with jax.enable_x64(cfg["precision"] == "float64"), catch_signals():
        try:
            if cfg.get("ensemble") is not None:
                from jaxdem.app.ensemble import run_ensemble
                history, final, traj, summary, extra = run_ensemble(cfg, checkpoint_path=ckpt, resume=resume)
            elif cfg["experiment"] == "silo":
                from jaxdem.app.silo import run_silo_config
                history, final, traj, summary, extra = run_silo_config(cfg)
            elif cfg["experiment"] == "explicit":
                history, final, traj, summary = run_explicit(cfg, checkpoint_path=ckpt, resume=resume)
                extra = None
            else:
                history, final, traj, summary, extra = run_lab(cfg, checkpoint_path=ckpt, resume=resume)
        except (RunInterrupted, SimulationError) as err:
            partial = getattr(err, "partial", None)
            err.result = None
            if partial is not None:
                h, f, t, s = partial[:4]
                groups = partial[4] if len(partial) > 4 else None  # a lab protocol's fabric
                s["total_wall_time_s"] = time.perf_counter() - t0
                s["versions"] = stack
                err.partial_summary = s
                if out is not None:
                    write_result(out, history=h, final=f, config_toml=dump_toml(cfg), summary=s, trajectory=t,
                                 extra=groups)
                    s["output"] = str(out)
                    err.result = str(out)
            raise
    summary["total_wall_time_s"] = time.perf_counter() - t0
    summary["versions"] = stack
    if out is not None:
        write_result(out, history=history, final=final, config_toml=dump_toml(cfg), summary=summary,
                     trajectory=traj, extra=extra)
        summary["output"] = str(out)
        if ckpt is not None and ckpt.exists():
            ckpt.unlink()  # the complete result supersedes it
    return summary


def summary_line(summary: dict) -> str:
    """The summary JSON as one line (NaN/inf as null)."""
    return json.dumps(json_safe(summary), allow_nan=False)

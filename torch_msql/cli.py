"""``torch-msql``: one command, one sub-command per job.

    torch-msql train --config configs/paper.yaml      learn (also: python -m torch_msql.train)
    torch-msql resume DIR                             continue an interrupted run
    torch-msql online --config configs/online.yaml    learn, detect a plant change, relearn
    torch-msql fit --config CFG --data log.csv        learn from a recorded log (also: python -m torch_msql.fit)
    torch-msql export --run-dir D --out K.npz         a run's learned controller as state-space matrices
    torch-msql report --out docs                      regenerate docs/report.md and its figures
    torch-msql compare --out docs                     the methods side by side
    torch-msql noise-study --out docs                 learning under measurement noise
    torch-msql config-reference                       the config keys, defaults and meanings

Each sub-command is the ``main(argv)`` of its module, imported only when chosen (the critic's
Lightning import takes seconds). Options, exit statuses and Ctrl-C are shared, in
:mod:`torch_msql.run.exits`: ``--config``, ``--out``/``--run-dir``, ``--set KEY=VALUE``,
``--debug``; 0 done, 2 bad input (one line), 1 internal error, 130/143 interrupted.
"""

from __future__ import annotations

import difflib
import importlib
import sys

from .run.exits import INTERRUPTS, Interrupted, end_startup, exit_status, signal_name

__all__ = ["COMMANDS", "main"]

# name -> (module with main(argv), one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("torch_msql.run.train_command", "learn a tracking controller from a config"),
    "resume": ("torch_msql.run.train_command", "continue an interrupted run: torch-msql resume DIR"),
    "online": ("torch_msql.run.online", "learn, detect a plant change and relearn"),
    "fit": ("torch_msql.run.fit", "learn from a recorded log (CSV, NPZ, Parquet): --config CFG --data FILE"),
    "export": ("torch_msql.run.export", "a run's learned controller as NPZ matrices: --run-dir D --out FILE.npz"),
    "report": ("torch_msql.studies.report", "regenerate the reproduction report and figures"),
    "compare": ("torch_msql.studies.compare", "compare the learners side by side"),
    "noise-study": ("torch_msql.studies.noise_study", "learning under measurement noise"),
    "config-reference": ("torch_msql.run.config", "print the config reference table"),
}


def _usage() -> str:
    width = max(map(len, COMMANDS))
    rows = "\n".join(f"  {name:<{width}}  {doc}" for name, (_, doc) in COMMANDS.items())
    return f"usage: torch-msql COMMAND [options]   (torch-msql COMMAND --help for its options)\n\n{rows}"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        close = difflib.get_close_matches(name, COMMANDS, n=1)
        hint = f"; did you mean '{close[0]}'?" if close else f"; choose one of {', '.join(COMMANDS)}"
        print(f"error: unknown command '{name}'{hint}", file=sys.stderr)
        return 2
    if name == "resume":
        if not rest or rest[0] in ("-h", "--help"):     # its own usage, not train's options
            print("usage: torch-msql resume DIR [--debug]\n\ncontinue the interrupted run in DIR "
                  "(its config.yaml and checkpoint.pt)", file=sys.stdout if rest else sys.stderr)
            return 0 if rest else 2
        rest = ["--resume", *rest] if not rest[0].startswith("-") else rest
    try:
        module = importlib.import_module(COMMANDS[name][0])
    except INTERRUPTS as exc:
        return exit_status(Interrupted(signal_name(exc), f"interrupted by {signal_name(exc)} while "
                                       "starting; nothing was written"), False)
    end_startup()
    try:
        return int(module.main(rest) or 0)
    except INTERRUPTS as exc:      # a command that does not use run_main
        return exit_status(exc, False)


if __name__ == "__main__":
    sys.exit(main())

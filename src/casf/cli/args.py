"""What every family of commands shares: the parser class, the command groups, option parsers and the checks run before any work."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path


class Parser(argparse.ArgumentParser):
    """argparse with its errors as every other user mistake: one line ``casf: error: ...``, exit status 2
    (argparse prints its usage block first; the line names the command's --help instead)."""

    def error(self, message: str):
        self.exit(2, f"casf: error: {message} (see '{self.prog} --help')\n")


@dataclass(frozen=True)
class Commands:
    """The sub-command groups a family of commands registers on: ``casf X``, ``casf plot X``, ``casf bench X``, ``casf train X``."""

    top: argparse._SubParsersAction
    plot: argparse._SubParsersAction
    bench: argparse._SubParsersAction
    train: argparse._SubParsersAction


def ints(text: str, option: str, least: int = 1) -> list[int]:
    """Integers >= ``least`` from "a,b" (a batch size, a count; with least 0 an index); anything else names the option."""
    try:
        values = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        values = []
    if not values or min(values) < least:
        kind = "positive" if least == 1 else f">= {least}"
        raise ValueError(f"{option} must be comma-separated {kind} integers, got {text!r}")
    return values


def floats(text: str, option: str) -> list[float]:
    """Positive finite numbers from "a,b"; anything else names the option."""
    try:
        values = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        values = []
    if not values or not all(0.0 < v < float("inf") for v in values):
        raise ValueError(f"{option} must be comma-separated positive numbers, got {text!r}")
    return values


def positive(args: argparse.Namespace, *names: str) -> None:
    """Each named option (when given) must be a positive number: counts, steps, resolutions, time steps."""
    for name in names:
        value = getattr(args, name)
        if value is not None and not 0 < value < float("inf"):
            raise ValueError(f"--{name.replace('_', '-')} must be a positive number, got {value}")


def note_resume(args: argparse.Namespace) -> None:
    """--resume with no train state in --out trains from the start (a restartable job's first run): say so."""
    if args.resume and not (Path(args.out) / "train_state.safetensors").is_file():
        print(f"casf: note: no train state in {args.out} to resume: training from step 0", file=sys.stderr)


def check_common_options(args: argparse.Namespace) -> None:
    """Before any work: seeds are non-negative (numpy refuses the others, torch takes them); output files must
    not be directories, output folders must not be files (``--out`` is a folder where the command says
    ``out_folder``); a --plot picture must have a format matplotlib writes."""
    seed = getattr(args, "seed", None)
    if seed is not None and not 0 <= seed < 2**63:
        raise ValueError(f"--seed must be a non-negative integer below 2**63, got {seed}")
    outputs = [("json", False), ("trajectories", False), ("plots", True), ("cache", True), ("plot", False),
               ("out", getattr(args, "out_folder", False))]
    for name, folder in outputs:
        value = getattr(args, name, None)
        if not value or not isinstance(value, str):
            continue
        if Path(value).exists() and Path(value).is_dir() != folder:
            raise ValueError(f"--{name} {value!r} is {'a file' if folder else 'a directory'}; give {'a folder' if folder else 'a file'}")
        above = next((p for p in Path(value).parents if p.exists() and not p.is_dir()), None)
        if above is not None:
            raise ValueError(f"--{name} {value!r} lies under {str(above)!r}, which is a file")
    if getattr(args, "plot", None):
        picture(args.plot, "--plot")
    if getattr(args, "trajectories", None):
        suffixed(args.trajectories, ".npz", "--trajectories")


def picture(path: str | Path, option: str) -> None:
    """A figure's file must have a format matplotlib writes: checked before the work that draws it."""
    from matplotlib.figure import Figure

    formats = Figure().canvas.get_supported_filetypes()
    if Path(path).suffix.lstrip(".").lower() not in formats:
        raise ValueError(f"{option} {str(path)!r}: give a picture file ({', '.join('.' + f for f in sorted(formats))})")


def suffixed(path: str | Path, suffix: str, option: str) -> None:
    """An output file whose writer appends ``suffix`` when it is missing must have no other suffix: ``d.txt`` would be
    written as ``d.txt.safetensors``."""
    if Path(path).suffix not in ("", suffix):
        raise ValueError(f"{option} {str(path)!r}: give a {suffix} file, e.g. {str(Path(path).with_suffix(suffix))!r}")

"""`iga`: the command line. A thin dispatcher over the stage modules' functions.

Subcommands are imported lazily, only when run, so `iga --help` and the robot-side commands
work on a machine that has only the base dependencies (numpy, onnxruntime, OpenCV).
Every user-facing error is an IgaError: one line on stderr and a specific exit code.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from iga_jax.errors import ConfigError, IgaError

# name -> (module, one-line summary). The module provides add_arguments(parser) and run(args), and
# may provide parse(parser, argv) and error_note(error) -> str (what its error line adds, e.g. train's
# count of writer-thread reports it folded); it must import only light modules at import time.
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("iga_jax.train.cli", "train the decoder on a feature cache"),
    "eval": ("iga_jax.closedloop.cli_eval", "evaluate a run on a feature cache (RUN/eval.json; per seen/unseen group into --report DIR), or `eval sim`: closed loop in simulation"),
    "cache": ("iga_jax.data.cli_cache", "feature caches: build | merge | migrate | synth | verify | info"),
    "data": ("iga_jax.data.cli", "datasets: validate | import | synth | show | augment"),
    "export": ("iga_jax.export.cli", "export a run as an ONNX bundle for the robot (decoder, vision, text, model card)"),
    "control": ("iga_jax.deploy.cli", "run the onnxruntime controller: image + instruction -> grasp or push action.json"),
    "serve": ("iga_jax.deploy.cli_serve", "serve the controller over HTTP/JSON (POST /v1/act), bundle loaded once"),
    "calibrate": ("iga_jax.deploy.cli_calibrate", "camera calibration: handeye (ChArUco, eye-to-hand) -> camera-to-base extrinsics"),
}
# "COMMAND WORD" -> module, for a command whose second word has a module of its own (`iga eval sim`:
# closedloop/cli.py beside `iga eval`'s cli_eval.py). Listed under its command's summary, not apart.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "eval sim": ("iga_jax.closedloop.cli", "closed-loop evaluation in simulation: success rates of grasp/push methods (docs/EVAL.md)"),
}


def parse_with_overrides(p: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """Flags as usual; every `section.field=value` (or `--section.field=value`) is an override."""
    args, unknown = p.parse_known_args(argv)
    bad = [u for u in unknown if not ("=" in u and "." in u.split("=")[0])]
    if bad:
        raise ConfigError(f"unrecognised argument(s): {' '.join(bad)} (overrides look like section.field=value)")
    args.overrides = unknown
    return args


def _top_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="iga",
        description="iga-jax: instruction-guided affordance (IGANet) training, export and robot control.",
        epilog="Commands:\n" + "\n".join(f"  {k:<10}{v[1]}" for k, v in COMMANDS.items()) + "\n\nRun 'iga COMMAND --help' for its flags.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("command", nargs="?", help="one of: " + ", ".join(COMMANDS))
    return p


def _note(module, e: IgaError) -> str:
    """The command's own addition to its one error line (its module's error_note, if it has one)."""
    note = getattr(module, "error_note", None)
    return note(e) if note is not None else ""


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        _top_parser().print_help()
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        import difflib

        close = difflib.get_close_matches(name, list(COMMANDS), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        print(f"iga: error: unknown command {name!r}{hint} (commands: {', '.join(COMMANDS)})", file=sys.stderr)
        return 2
    if rest and f"{name} {rest[0]}" in SUBCOMMANDS:
        name, rest = f"{name} {rest[0]}", rest[1:]
    module_name, summary = SUBCOMMANDS.get(name) or COMMANDS[name]
    module = importlib.import_module(module_name)
    parser = argparse.ArgumentParser(prog=f"iga {name}", description=summary, formatter_class=argparse.RawDescriptionHelpFormatter)
    module.add_arguments(parser)
    try:
        args = module.parse(parser, rest) if hasattr(module, "parse") else parser.parse_args(rest)
        return int(module.run(args) or 0)
    except IgaError as e:
        print(f"iga {name}: error: {e}{_note(module, e)}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"iga {name}: interrupted", file=sys.stderr)
        return 130
    except OSError as e:
        # A full disk in code that has no handler of its own is still one line, not a traceback.
        from iga_jax import io

        if not io.is_disk_full(e):
            raise
        err = io.disk_full_error(e.filename or ".", "writing")
        print(f"iga {name}: error: {err}{_note(module, err)}", file=sys.stderr)
        return err.exit_code


if __name__ == "__main__":
    sys.exit(main())

"""`beacon teleop`: record human demonstrations with the keyboard GUI (experts/teleop.py).

pygame is imported only when the command runs, so the other commands never load it.
"""

from __future__ import annotations

import argparse
import os
import sys

from beacon_rl.cli.arg_types import k_spec, non_negative_int, positive_int
from beacon_rl.experts.teleop_keys import key_help
from beacon_rl.files import UserError
from beacon_rl.tasks import DOMAINS

HELP = "record human demonstrations with a keyboard teleoperation window (stalk or door)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--domain", choices=DOMAINS, required=True)
    parser.add_argument(
        "--out", required=True, help="dataset folder (new, empty or a human dataset); kept episodes are appended"
    )
    parser.add_argument(
        "--seed", type=non_negative_int, default=0, help="seeds the scenes and the filter (use a new one per session)"
    )
    parser.add_argument(
        "--k", type=k_spec, default=None, help='stalk estimate noise scale: "1.0" or a range "0:1" (default 1.0)'
    )
    parser.add_argument(
        "--particles", type=positive_int, default=None, help="particles N of the stalk filter (default 1000)"
    )
    parser.add_argument(
        "--keep-failed",
        action="store_true",
        help="also store episodes that end in failure (a missed deploy); by default only successes are stored",
    )
    parser.add_argument("--show-truth", action="store_true", help="draw the hidden stalk / the door's unlock state")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = "\n".join(
        f"keys ({domain}):\n" + "\n".join("  " + line for line in key_help(domain)) for domain in DOMAINS
    )


def check_display() -> None:
    """Refuse to start without a display: SDL then falls back to an offscreen window that no key ever
    reaches, and the session would wait for ever. A driver the user chose (SDL_VIDEODRIVER) is theirs."""
    import pygame

    if os.environ.get("SDL_VIDEODRIVER"):
        return
    absent = sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if not absent:
        pygame.display.init()
        absent = pygame.display.get_driver() in ("offscreen", "dummy")
    if absent:
        pygame.display.quit()
        raise UserError("no display to open the teleop window on: run it in a desktop session (or ssh -X)")


def run(args: argparse.Namespace) -> int:
    import pygame

    from beacon_rl.experts.teleop import WINDOW_SIZE, make_teleop_session, pygame_events

    if args.domain == "door" and args.particles is not None:
        raise UserError("--particles sets the stalk's particle filter; the door's belief has none")
    check_display()
    particles = 1000 if args.particles is None else args.particles
    session = make_teleop_session(
        args.domain, args.out, args.seed, args.k, particles, args.show_truth, keep_failed=args.keep_failed
    )
    screen = pygame.display.set_mode(WINDOW_SIZE)
    pygame.display.set_caption(f"beacon teleop: {args.domain} -> {args.out}")
    pygame.key.set_repeat(300, 80)  # a held key keeps stepping
    interrupted = False
    try:
        session.run(pygame_events(), screen)
    except KeyboardInterrupt:  # Ctrl-C: the finished episodes are already on disk
        interrupted = True
    finally:
        pygame.display.quit()
    how = "interrupted; " if interrupted else ""
    print(
        f"teleop {args.domain}: {how}saved {session.saved} episodes ({session.failed} failed), "
        f"discarded {session.discarded} -> {args.out}"
    )
    return 130 if interrupted else 0

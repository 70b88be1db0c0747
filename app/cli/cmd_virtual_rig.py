"""``lumistage virtual-rig serve``: run a virtual LED controller on loopback until Ctrl-C."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "virtual-rig", help="serve a virtual LED controller (the protocol of docs/protocol.md)",
        description="Run a virtual LED controller that speaks the Lumistage LED protocol, so that "
        "captures and the studio can connect to it as to a real rig.")
    sub = parser.add_subparsers(dest="virtual_rig_command", metavar="ACTION", required=True)
    serve = sub.add_parser("serve", help="serve on loopback TCP (or a pty) until Ctrl-C")
    serve.add_argument("--rig", default="mini", help="built-in rig name or rig file (default: mini)")
    serve.add_argument("--port", type=int, default=0,
                       help="TCP port on 127.0.0.1 (default 0: a free port, printed)")
    serve.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal instead of TCP")
    serve.add_argument("--slots", type=int, default=64, help="pattern slots of the controller (default 64)")
    serve.add_argument("--until-stdin-closes", action="store_true",
                       help="also stop when standard input closes: the program that started this "
                       "controller stops it by closing the pipe, or by exiting however it exits")
    serve.set_defaults(func=run_serve)


def run_serve(args: argparse.Namespace) -> int:
    import signal
    import sys
    import threading

    from pipeline.device import start_virtual_controller
    from pipeline.device.protocol import MAX_SLOTS
    from pipeline.errors import LumistageError
    from pipeline.physics.rig import load_rig

    if not 0 <= args.port <= 65535:
        raise LumistageError(f"--port: {args.port} is not a TCP port (0..65535)")
    if not 1 <= args.slots <= MAX_SLOTS:
        raise LumistageError(f"--slots: {args.slots} is not in 1..{MAX_SLOTS} "
                             "(a STATUS reply must fit one frame)")
    rig = load_rig(args.rig)
    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    # a service manager's stop is a Ctrl-C too; and SIGINT is set explicitly because a
    # process started from a background job inherits it ignored
    signal.signal(signal.SIGTERM, on_term)
    signal.signal(signal.SIGINT, on_term)
    handle = start_virtual_controller(rig, port=None if args.pty else args.port, slots=args.slots)
    # announce only inside the try: a host may connect and stop us at once (Ctrl-C right
    # after the line appears must still be a clean stop, not "interrupted")
    try:
        print(f"virtual LED controller for rig {rig.name} ({rig.num_leds} LEDs, {args.slots} slots) "
              f"at {handle.url}", flush=True)
        print(f"connect with: --device {handle.url}   (Ctrl-C to stop)", flush=True)
        closed = threading.Event()
        if args.until_stdin_closes:
            threading.Thread(target=lambda: (sys.stdin.buffer.read(), closed.set()), daemon=True,
                             name="stdin-watch").start()
        while handle.running and not closed.wait(0.2):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        handle.stop()
    print("virtual LED controller stopped", flush=True)
    return 0

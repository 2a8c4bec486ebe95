"""Process set-up shared by the commands and the web demo: torch threads, the listening port."""

from __future__ import annotations

__all__ = ["set_threads", "resolve_precision", "check_port", "UsageError"]


class UsageError(ValueError):
    """A problem with how a command was called (an option's value or a missing companion
    option), raised below the argument parser; the command line exits 2 for it, as for its own
    usage errors, and 1 for other ValueErrors (bad data, a damaged model)."""


def set_threads(threads: int | None, reserve: int = 0) -> int:
    """torch's CPU threads: `threads` as given, or (None) the cores other programs leave free,
    less `reserve` cores kept for our own background work (`dcmotion.cpu.set_threads`; at
    least 1). Returns the count; ValueError below 1."""
    from dcmotion.cpu import set_threads as set_cpu_threads

    if threads is not None and threads < 1:
        raise ValueError(f"--threads must be at least 1, got {threads}")
    return set_cpu_threads(threads, reserve=reserve)


def resolve_precision(name: str) -> str:
    """--precision: "float32", "bfloat16", or "auto" (bfloat16 where the CPU computes it
    natively, `dcmotion.cpu.native_bfloat16`, else float32)."""
    if name == "auto":
        from dcmotion.cpu import native_bfloat16

        return "bfloat16" if native_bfloat16() else "float32"
    return name


def check_port(host: str, port: int) -> None:
    """ValueError naming host:port when nothing can listen there (in use, or no such address)."""
    import socket

    if not 1 <= int(port) <= 65535:
        raise UsageError(f"--port {port}: expected 1 to 65535")
    try:
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as sock:
            # as the server will: a port in TIME_WAIT is free, one with a listener is not
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((host, int(port)))
    except OSError as exc:
        raise ValueError(
            f"cannot listen on {host}:{port} ({exc.strerror or exc}); pick another "
            "port with --port, or stop the program using it"
        ) from None

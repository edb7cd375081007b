"""LiDAR detection in a second process beside the camera detector (`calib detect` on long bags).

The parent starts `python -m calibrefine_cli.detect.worker` and talks to it over its stdin/stdout with
pickled messages, one request -> one reply, in order:

    ("start", extract_dir, LidarDetectConfig, imported boxes or None) -> ground plane, background seconds
    ("frames", [frame, ...])  -> (clusters per frame, read seconds, detect seconds)

A reply is ("ok", value) or ("error", exception). A plain subprocess (not multiprocessing) keeps the
parent free of start-method pitfalls: nothing re-imports the caller's main module, and no threads are
forked.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import subprocess
import sys
from typing import IO, Any

from calibrefine_cli.errors import WorkerError


class WorkerClient:
    """The parent's end: requests are queued on the worker's stdin, replies read in order."""

    def __init__(self) -> None:
        environment = dict(os.environ)
        # the child imports this package exactly as the parent did (an install or a source checkout)
        environment["PYTHONPATH"] = os.pathsep.join(path for path in sys.path if path)
        self.process = subprocess.Popen(
            [sys.executable, "-m", "calibrefine_cli.detect.worker"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=environment,
        )
        self.pending = 0

    def send(self, *message: Any) -> None:
        assert self.process.stdin is not None
        try:
            pickle.dump(message, self.process.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self.process.stdin.flush()
        except BrokenPipeError as error:
            raise WorkerError(self._died()) from error
        self.pending += 1

    def receive(self) -> Any:
        """The next reply's value; the worker's error is raised here."""
        assert self.process.stdout is not None
        try:
            status, value = pickle.load(self.process.stdout)
        except (EOFError, pickle.UnpicklingError) as error:
            raise WorkerError(self._died()) from error
        self.pending -= 1
        if status == "error":
            raise value
        return value

    def _died(self) -> str:
        code = self.process.poll()
        return (
            f"the LiDAR detection worker process exited (code {code}); "
            "to detect in one process, rerun with `calib --config FILE` where FILE sets "
            "lidar: {parallel_min_frames: -1}"
        )

    def close(self) -> None:
        """Close both pipes (a worker still busy then stops at its next reply) and reap the process."""
        for stream in (self.process.stdin, self.process.stdout):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def serve(requests: IO[bytes], replies: IO[bytes]) -> None:
    """The worker's loop: answer requests until the parent closes the pipe.

    Replies are written by a thread, so the worker keeps detecting the frames it was asked for while
    the parent is still busy (building its camera background) and not yet reading: a reply of 16
    sweeps is ~0.4 MB, far more than a pipe holds."""
    import queue
    import threading

    from calibrefine_cli.detect.sweeps import LidarPipeline

    outbox: queue.Queue[bytes | None] = queue.Queue()
    parent_gone = threading.Event()

    def write_replies() -> None:
        while (payload := outbox.get()) is not None:
            try:
                replies.write(payload)
                replies.flush()
            except (BrokenPipeError, OSError):  # the parent stopped (finished early, failed or interrupted)
                parent_gone.set()
                return

    writer = threading.Thread(target=write_replies, name="replies", daemon=True)
    writer.start()
    pipeline: LidarPipeline | None = None
    try:
        while not parent_gone.is_set():
            try:
                message = pickle.load(requests)
            except EOFError:
                return
            try:
                if message[0] == "start":
                    pipeline = LidarPipeline(*message[1:])
                    reply: tuple[str, Any] = ("ok", (pipeline.background.ground, pipeline.background_s))
                elif message[0] == "frames" and pipeline is not None:
                    reply = ("ok", pipeline.frames(message[1]))
                else:
                    reply = ("error", WorkerError(f"unexpected request {message[0]!r}"))
            except Exception as error:  # sent to the parent, which raises it
                reply = ("error", error)
            outbox.put(pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL))
    finally:
        outbox.put(None)
        writer.join()


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it closes the pipes
    # replies get their own copy of stdout; anything else printed goes to stderr, not into the protocol
    reply_stream = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    serve(sys.stdin.buffer, reply_stream)

"""python -m actjax.serve: one compiled policy behind a websocket, for a robot computer elsewhere.

    python -m actjax.serve --checkpoint runs/aloha_solo_act_o_tau-20261213 [--host 127.0.0.1] [--port 8000]

    client = PolicyClient("ws://gpu-box:8000")   # client.config, client.norm_stats: the checkpoint's
    chunk = client.infer_chunk(obs)              # numpy (..., k, A) in real units, as Policy.infer_chunk

`hw.deploy --server ws://HOST:PORT` runs the 50 Hz loop with such a client in place of the
in-process policy (hw/README.md says what happens when the server is slow or gone).

Protocol: msgpack messages over one websocket per client (openpi's policy server works the
same way); numpy arrays travel as {"__ndarray__": True, "dtype", "shape", "data": raw bytes}.
  on connect   server -> client  {"config": Config JSON, "norm_stats": NormStats JSON, "run": str}
  per request  client -> server  the observation dict, any leading batch shape
               server -> client  {"chunk": array} or {"error": message} (the connection stays up)
One inference runs at a time: requests from several clients wait in arrival order on one lock,
and the inference itself runs on a worker thread so the event loop keeps answering pings.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import threading
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import tyro
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed, WebSocketException
from websockets.sync.client import ClientConnection, connect

from actjax.cli import UserError, entry_point
from actjax.config import Config, InferenceDtype
from actjax.normalize import NormStats

# Three 480x640 cameras are 2.8 MB a request; the default 1 MiB limit would refuse them.
MAX_MESSAGE_BYTES = 64 * 2**20


class PolicyServerError(UserError, ConnectionError):
    """The policy server cannot be reached, went away, or took too long to answer."""


class RemoteInferenceError(ValueError):
    """The server refused an observation (wrong keys, shapes, dtypes); its message says why."""


# -- wire format --------------------------------------------------------------------------------


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic):
        arr = np.ascontiguousarray(obj)
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"cannot send a {arr.dtype} array; send numbers (bool, int, float)")
        return {"__ndarray__": True, "dtype": arr.dtype.str, "shape": list(arr.shape),
                "data": arr.tobytes()}
    if hasattr(obj, "__array__"):  # jax arrays
        return _encode(np.asarray(obj))
    raise TypeError(f"cannot send {type(obj).__name__}; send numpy arrays in nested dicts")


def _decode(d: dict) -> Any:
    if d.get("__ndarray__"):
        return np.frombuffer(d["data"], np.dtype(d["dtype"])).reshape(d["shape"])
    return d


pack = functools.partial(msgpack.packb, default=_encode)
unpack = functools.partial(msgpack.unpackb, object_hook=_decode)


# -- server -------------------------------------------------------------------------------------


class PolicyServer:
    """Serves `infer_chunk` (a Policy's, or anything with its call shape) to websocket clients."""

    def __init__(self, policy, host: str = "127.0.0.1", port: int = 8000, run: str = ""):
        self.policy = policy
        self.host, self.port = host, port
        self.metadata = {"config": policy.config.to_json(), "norm_stats": policy.norm_stats.to_json(),
                         "run": run}
        self._lock: asyncio.Lock | None = None
        self.requests = 0

    async def _handle(self, ws: ServerConnection) -> None:
        await ws.send(pack(self.metadata))
        try:
            async for message in ws:
                await ws.send(await self._answer(message))
        except ConnectionClosed:
            pass  # a client that went away mid-request: nothing to answer

    async def _answer(self, message: bytes) -> bytes:
        try:
            obs = unpack(message)
        except (ValueError, TypeError, msgpack.UnpackException) as e:
            return pack({"error": f"unreadable request ({type(e).__name__}: {e}); send a "
                                  "msgpack observation dict (actjax.serve.PolicyClient does)"})
        async with self._lock:  # one inference at a time, clients in arrival order
            self.requests += 1
            try:
                chunk = await asyncio.to_thread(self.policy.infer_chunk, obs)
            except (ValueError, KeyError, TypeError) as e:  # a bad observation, not a server fault
                return pack({"error": f"{type(e).__name__}: {e}"})
        return pack({"chunk": np.asarray(chunk)})

    async def serve(self, ready: threading.Event | None = None,
                    stop: asyncio.Event | None = None) -> None:
        """Serve until `stop` is set (forever without one)."""
        self._lock = asyncio.Lock()
        async with serve(self._handle, self.host, self.port, max_size=MAX_MESSAGE_BYTES,
                         compression=None) as server:
            self.port = server.sockets[0].getsockname()[1]  # the one picked for port 0
            if ready is not None:
                ready.set()
            await (stop.wait() if stop is not None else asyncio.Future())


class ServerThread:
    """A PolicyServer on a background thread (tests, benchmarks, notebooks); port 0 picks one."""

    def __init__(self, policy, host: str = "127.0.0.1", port: int = 0):
        self.server = PolicyServer(policy, host, port)
        self._loop = asyncio.new_event_loop()
        self._stop = asyncio.Event()
        ready = threading.Event()
        self._thread = threading.Thread(target=self._loop.run_until_complete,
                                        args=(self.server.serve(ready, self._stop),),
                                        daemon=True, name="policy-server")
        self._thread.start()
        if not ready.wait(30):
            raise RuntimeError("policy server did not start listening within 30 s")

    @property
    def url(self) -> str:
        return f"ws://{self.server.host}:{self.server.port}"

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)

    def __enter__(self) -> ServerThread:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- client -------------------------------------------------------------------------------------


class PolicyClient:
    """A remote policy with Policy's call shape: `infer_chunk(obs)`, `config`, `norm_stats`.

    Every request waits at most `timeout_s` for its answer. A timeout, a refused connection or a
    server that went away raise PolicyServerError and close the client (a late answer must not
    be taken for the next request's); a refused observation raises RemoteInferenceError.
    """

    def __init__(self, url: str, timeout_s: float = 1.0, open_timeout_s: float = 10.0):
        self.url, self.timeout_s = url, timeout_s
        self._exit = contextlib.ExitStack()  # connect() is a context manager; closed in close()
        try:
            self._ws: ClientConnection | None = self._exit.enter_context(connect(
                url, open_timeout=open_timeout_s, max_size=MAX_MESSAGE_BYTES, compression=None))
            hello = unpack(self._ws.recv(timeout=open_timeout_s))
        except (OSError, TimeoutError, WebSocketException) as e:
            self._exit.close()
            raise PolicyServerError(f"cannot reach the policy server at {url} ({type(e).__name__}: "
                                    f"{e}); start it with `python -m actjax.serve --checkpoint RUN "
                                    "--host HOST --port PORT` and check the address") from None
        self.config = Config.from_json(hello["config"])
        self.norm_stats = NormStats.from_json(hello["norm_stats"])
        self.run = hello.get("run", "")

    def infer_chunk(self, obs: dict) -> np.ndarray:
        if self._ws is None:
            raise PolicyServerError(f"the connection to {self.url} was closed after an earlier "
                                    "failure; connect a new PolicyClient")
        try:
            self._ws.send(pack(obs))
            reply = unpack(self._ws.recv(timeout=self.timeout_s))
        except TimeoutError:
            self.close()
            raise PolicyServerError(f"the policy server at {self.url} did not answer within "
                                    f"{self.timeout_s:g} s") from None
        except (OSError, WebSocketException) as e:
            self.close()
            raise PolicyServerError(f"lost the policy server at {self.url} ({type(e).__name__}: "
                                    f"{e})") from None
        if "error" in reply:
            raise RemoteInferenceError(f"the policy server refused the observation: {reply['error']}")
        return reply["chunk"]

    def close(self) -> None:
        self._ws = None
        self._exit.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# -- command ------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ServeArgs:
    """Serve a trained policy to remote clients (hw.deploy --server ws://HOST:PORT)."""

    checkpoint: Path  # training run folder (runs/<config>-<timestamp>)
    step: int | None = None  # checkpoint step; default: best validation, else latest
    # "auto": bf16 where this CPU multiplies bf16 natively (AVX512-BF16, AMX), else float32
    # (the faster path of each, bench/RESULTS.md); "config": the checkpoint's; or name one
    compute_dtype: InferenceDtype = "auto"
    # the weights compiled into the program as constants (Policy's freeze): ≈ 10 % off a CPU
    # chunk, 11-34 % off an H100's (bench/RESULTS.md), for a second copy of them in memory and a
    # longer first compile (3 cameras on an H100: 25-30 s against 9-11 s)
    freeze: bool = True
    host: str = "127.0.0.1"  # 0.0.0.0 to accept other machines (an open port: trusted networks only)
    port: int = 8000


def main(argv: list[str] | None = None) -> None:
    from actjax.policy import Policy  # loads jax and the model: not needed by the client side

    args = tyro.cli(ServeArgs, args=argv)
    policy = Policy.load(args.checkpoint, args.step, compute_dtype=args.compute_dtype, freeze=args.freeze)
    server = PolicyServer(policy, args.host, args.port, run=str(args.checkpoint))
    print(f"serving {policy.config.name} ({policy.config.variant.value}) from {args.checkpoint} "
          f"step {policy.step} on ws://{args.host}:{args.port}; "
          f"{policy.config.model.compute_dtype} compute, compiled in {policy.compile_s:.1f} s",
          flush=True)
    try:
        asyncio.run(server.serve())
    except KeyboardInterrupt:
        print(f"stopped after {server.requests} requests", flush=True)
    except OSError as e:  # the port is taken, the host is not this machine's
        raise PolicyServerError(f"cannot listen on {args.host}:{args.port} ({e}); choose another "
                                "--port or --host") from None


if __name__ == "__main__":
    entry_point(main)

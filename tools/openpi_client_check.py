"""Drives a running `pi0 serve-policy` with openpi's own client (`openpi-client` from PyPI).

Checks the metadata, action shapes for the native and LIBERO-style dicts, a fixed noise, the error path
(missing key, wrong dtype, prompt over the token limit: a clear message, and the server goes on
serving new connections) and the API key. Prints one JSON object with what it saw; exits 1 on a
failed check. Used by `low_level/tests/serving.rs`.

    python tools/openpi_client_check.py --port 8000 [--api-key KEY]
"""

import argparse
import json
import sys
import time

import numpy as np
from openpi_client import websocket_client_policy as wcp


def native_obs(meta, rng, prompt="pick up the red cup"):
    s = meta["image_size"]
    return {
        "images": {c: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for c in meta["cameras"]},
        "state": rng.standard_normal(meta["state_dim"]).astype(np.float32),
        "prompt": prompt,
    }


def libero_obs(meta, rng):
    return {
        "observation/image": rng.integers(0, 256, (128, 160, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (128, 160, 3), dtype=np.uint8),
        "observation/state": rng.standard_normal(meta["state_dim"]).astype(np.float32),
        "prompt": "put the red cup in the dish bin",
    }


def expect_error(client, obs, needle):
    try:
        client.infer(obs)
    except RuntimeError as e:
        msg = str(e)
        assert needle in msg, f"error {msg!r} does not mention {needle!r}"
        return msg.splitlines()[-1]
    raise AssertionError(f"no error for a request that lacks {needle!r}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--api-key")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    out = {}

    if a.api_key:
        try:
            wcp.WebsocketClientPolicy(a.host, a.port, api_key="wrong-" + a.api_key)
            raise AssertionError("a wrong API key was accepted")
        except Exception as e:  # websockets' InvalidStatus (HTTP 401)
            out["wrong_key"] = type(e).__name__ + ": " + str(e)
            assert "401" in str(e), str(e)

    client = wcp.WebsocketClientPolicy(a.host, a.port, api_key=a.api_key)
    meta = client.get_server_metadata()
    out["metadata"] = meta
    h, d = meta["action_horizon"], meta["action_dim"]

    t0 = time.perf_counter()
    r = client.infer(native_obs(meta, rng))
    out["client_ms"] = (time.perf_counter() - t0) * 1e3
    assert r["actions"].shape == (h, d), r["actions"].shape
    assert r["actions"].dtype == np.float32
    assert np.isfinite(r["actions"]).all()
    out["native_shape"] = list(r["actions"].shape)
    out["server_timing"] = {k: float(v) for k, v in r["server_timing"].items()}
    out["policy_timing"] = {k: float(v) for k, v in r["policy_timing"].items()}

    r = client.infer(libero_obs(meta, rng))
    assert r["actions"].shape == (h, d), r["actions"].shape
    assert "prev_total_ms" in r["server_timing"], r["server_timing"]
    out["libero_shape"] = list(r["actions"].shape)

    # A fixed noise, as lerobot's predict_action_chunk(batch, noise=...) takes it: the same
    # noise gives the same chunk, another noise another chunk.
    obs = native_obs(meta, rng)
    noise = np.random.default_rng(7).standard_normal(meta["noise_shape"]).astype(np.float32)
    first = client.infer({**obs, "noise": noise})["actions"]
    again = client.infer({**obs, "noise": noise[None]})["actions"]
    other = client.infer({**obs, "noise": -noise})["actions"]
    assert np.array_equal(first, again), "the same noise gave different chunks"
    assert not np.array_equal(first, other), "another noise gave the same chunk"
    out["noise_shape"] = meta["noise_shape"]
    out["fixed_noise_repeats"] = True

    # Each bad request ends its connection with a message; a new connection is served.
    errors = {}
    bad = native_obs(meta, rng)
    del bad["prompt"]
    errors["missing_key"] = expect_error(client, bad, "prompt")
    client = wcp.WebsocketClientPolicy(a.host, a.port, api_key=a.api_key)
    bad = native_obs(meta, rng)
    bad["images"][meta["cameras"][0]] = bad["images"][meta["cameras"][0]].astype(np.int64)
    errors["wrong_dtype"] = expect_error(client, bad, "uint8")
    client = wcp.WebsocketClientPolicy(a.host, a.port, api_key=a.api_key)
    bad = native_obs(meta, rng)
    bad["images"][meta["cameras"][0]] = bad["images"][meta["cameras"][0]][:, :, :2]
    errors["wrong_shape"] = expect_error(client, bad, "3-channel")
    client = wcp.WebsocketClientPolicy(a.host, a.port, api_key=a.api_key)
    errors["long_prompt"] = expect_error(client, native_obs(meta, rng, "pick up the red cup " * 20), "tokens")
    client = wcp.WebsocketClientPolicy(a.host, a.port, api_key=a.api_key)
    bad = {**native_obs(meta, rng), "noise": np.zeros((3, 3), dtype=np.float32)}
    errors["noise_shape"] = expect_error(client, bad, "noise")
    out["errors"] = errors

    client = wcp.WebsocketClientPolicy(a.host, a.port, api_key=a.api_key)
    r = client.infer(native_obs(meta, rng))
    assert r["actions"].shape == (h, d)
    out["served_after_errors"] = True
    print(json.dumps(out))


if __name__ == "__main__":
    try:
        main()
    except AssertionError as e:
        print(json.dumps({"failed": str(e)}))
        sys.exit(1)

"""The environment and the trained policies where other tools work (the optional extra `interop`).

- `pettingzoo_env.py`: `ATCParallelEnv`, a PettingZoo ParallelEnv over one episode stream of ATCEnv, one
  agent per aircraft (RLlib, BenchMARL, Tianshou, TorchRL's PettingZooWrapper).
- `policy.py`: a trained network as arrays in, actions out (`TorchPolicy`, `load_network`), and any such
  policy as a TensorDict policy for `play` / `evaluate_policy` (`TensorDictPolicy`).
- `onnx_export.py`: a checkpoint to ONNX (dynamic aircraft and intruder counts) or TorchScript; the command
  is `python -m atc_torchrl export` (commands/export.py).
- `onnx_policy.py`: `OnnxPolicy`, the exported file run by onnxruntime (numpy only: no torch needed).

Nothing here is imported by the package itself: each module imports its optional packages at the top.
"""

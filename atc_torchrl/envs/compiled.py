"""The env's compile plumbing: its graphs as private torch.compile copies, and their flags in and out.

A step is two graphs: the step (motion, separation, reward, LOS, departures, arrivals) and the observation
(intruder selection, features, flags, statistics), each specialised to the compacted width; resets of some
episodes observe with their own copies (any count of episodes: dynamic shapes).
"""

from __future__ import annotations

import types

import torch

STEP_FLAGS = ("entered", "left", "los", "success", "left_now", "entering", "done", "truncated")
OBS_FLAGS = ("mask", "agent_done", "agent_term", "done", "terminated", "truncated", "over_env", "any_over")


def flags_out(d: dict) -> dict:
    """In a compiled graph, boolean results leave as float 0.0 / 1.0: a compiled CPU kernel writes bool outputs
    several times slower than float ones."""
    if not torch.compiler.is_compiling():
        return d
    return {k: v.float() if isinstance(v, torch.Tensor) and v.dtype == torch.bool else v for k, v in d.items()}


def flags_in(d: dict, keys) -> dict:
    """The other side of flags_out: these keys back to bool (a no-op for an eager call)."""
    for k in keys:
        if d[k].dtype != torch.bool:
            d[k] = d[k].to(torch.bool)
    return d


def compiled(method, compile_: bool, dynamic: bool = False):
    """The bound `method` as a graph of its own (or itself when not compiling). A private copy of the
    function's code per env and graph: torch.compile keeps its graphs (and their recompile limit) per code
    object, so envs of other shapes in this process share nothing."""
    if not compile_:
        return method
    f = method.__func__
    own = types.FunctionType(f.__code__.replace(), f.__globals__, f.__name__, f.__defaults__, f.__closure__)
    return torch.compile(types.MethodType(own, method.__self__), dynamic=dynamic)

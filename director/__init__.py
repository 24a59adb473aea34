"""director: Director (Hafner et al., NeurIPS 2022) in PyTorch.

    import director
    logdir = director.train("pinpad_three", steps=20000)
    agent = director.load(logdir)
    action, state = agent.act(obs)

`train`, `load` and `TrainedAgent` live in `director.api` (docs/api.md); they are imported on first use,
so `import director` stays light.
"""

__version__ = "0.1.0"
__all__ = ["TrainedAgent", "load", "train", "__version__"]


def __getattr__(name: str):
    if name in ("train", "load", "TrainedAgent"):
        from director import api
        return getattr(api, name)
    raise AttributeError(f"module 'director' has no attribute '{name}'")

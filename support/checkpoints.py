"""support/checkpoints.py: what lets today's 03_policy.py load a checkpoint an older one wrote."""

DEMO_SWITCHES = ("train_bench", "latency_calls")  # 03_policy's demo flags, which some checkpoints saved


def upgrade_config(config):
    """A checkpoint's saved policy Config (a dict) -> the keyword arguments of today's Config. A checkpoint
    written before FiLM existed has the plain encoder (film=False); the demo's switches are dropped."""
    config = {"film": False, **config}
    for switch in DEMO_SWITCHES:
        config.pop(switch, None)
    return config

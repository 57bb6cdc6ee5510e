"""``torch.hub`` entry points of flowdepth, for a local clone (nothing is downloaded).

    model = torch.hub.load("path/to/flowdepth", "flowdepth", source="local", weights="w.safetensors")

``weights`` is a file written by ``flowdepth export`` (or ``FlowDepthNet.save_pretrained``);
without it the network of ``variant`` is randomly initialised. The package must be importable
(``pip install -e .`` in the clone, which also builds the C++ ops).
"""

dependencies = ["torch", "numpy"]


def flowdepth(variant: str = "VI", weights: str | None = None, map_location: str = "cpu"):
    """The depth + flow network (paper variants I-VI), in eval mode when ``weights`` is given."""
    from flowdepth.models import FlowDepthNet, ModelConfig

    if weights is not None:
        return FlowDepthNet.from_pretrained(weights, map_location=map_location)
    return FlowDepthNet(ModelConfig.variant(variant))

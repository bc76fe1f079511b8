"""The learned implicit distance function Γ(q, y): weights format, torch model, training, eval."""

from idf.model.weights import Architecture, IdfWeights, load_weights, save_weights

__all__ = ["Architecture", "IdfWeights", "load_weights", "save_weights"]

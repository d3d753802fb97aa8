"""Layer 0: pure-JAX neural networks (no flax): layers as ``(init, apply)`` pairs over plain pytrees,
initialisers by name, a cheap hash RNG, and models (MLP, CNN regressor, UNet). See ``arj.nn.layers``."""
from arj.nn import hashrng
from arj.nn.init import INITIALIZERS, bias_initializer, get_initializer
from arj.nn.layers import (ACTIVATIONS, Activation, AvgPool, Conv, ConvTranspose, Dense, Dropout, Flatten, Gelu,
                           GroupNorm, Identity, Layer, LayerNorm, MaxPool, Relu, Sigmoid, Softplus, Tanh,
                           Upsample, count_params, dropout, norm_layer, serial)
from arj.nn.models import cnn_regressor, head_size, mlp, unet

__all__ = ["hashrng", "INITIALIZERS", "bias_initializer", "get_initializer", "ACTIVATIONS", "Activation",
           "AvgPool", "Conv", "ConvTranspose", "Dense", "Dropout", "Flatten", "Gelu", "GroupNorm", "Identity",
           "Layer", "LayerNorm", "MaxPool", "Relu", "Sigmoid", "Softplus", "Tanh", "Upsample", "count_params",
           "dropout", "norm_layer", "serial", "cnn_regressor", "head_size", "mlp", "unet"]

"""The TRFP algorithm in torch: networks, the hybrid sampler, losses, agent, buffer, optimizers,
precision and numerics, the compiled kernels, diagnostics, and the sampler as an ONNX graph."""

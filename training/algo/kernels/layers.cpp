// The networks' layer stacks as one C++ call each: Linear (or the twin critics' batched
// baddbmm) with Mish between, the input cast to the weights' dtype and the output to fp32
// (fp64 stays fp64: the export's parity reference), as training/networks.py's Python path
// does. The ops are ATen's own, so autograd records them as usual; what this saves is the
// Python between them (module calls, argument parsing): ~80 network evaluations per
// update, ~1 ms of a 20 ms one-thread update.
// Appended to mish.cpp's source (mish_autograd is defined there).

torch::Tensor mlp_forward(torch::Tensor x, const std::vector<torch::Tensor>& weights,
                          const std::vector<torch::Tensor>& biases) {
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(), "mlp_forward: one bias per weight");
  x = x.to(weights[0].scalar_type());
  const size_t last = weights.size() - 1;
  for (size_t i = 0; i <= last; ++i) {
    x = at::linear(x, weights[i], biases[i]);
    if (i < last) x = mish_autograd(x);
  }
  return x.scalar_type() == at::kDouble ? x : x.to(at::kFloat);
}

// Twin critics: weights [2, in, out], biases [2, 1, out]; x [B, in] -> Q-values [2, B].
// ``detach`` uses the weights as constants (the actor loss differentiates the action only).
torch::Tensor twin_forward(torch::Tensor x, const std::vector<torch::Tensor>& weights,
                           const std::vector<torch::Tensor>& biases, bool detach) {
  TORCH_CHECK(!weights.empty() && weights.size() == biases.size(), "twin_forward: one bias per weight");
  x = x.to(weights[0].scalar_type()).unsqueeze(0).expand({2, -1, -1});
  const size_t last = weights.size() - 1;
  for (size_t i = 0; i <= last; ++i) {
    const auto& w = detach ? weights[i].detach() : weights[i];
    const auto& b = detach ? biases[i].detach() : biases[i];
    x = at::baddbmm(b, x, w);
    if (i < last) x = mish_autograd(x);
  }
  x = x.squeeze(-1);
  return x.scalar_type() == at::kDouble ? x : x.to(at::kFloat);
}

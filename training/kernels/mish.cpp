// Mish forward and backward in one pass each, for fp32, fp64 and bf16 CPU tensors, computed
// in fp32 registers (fp64 in fp64) with one exp per element: with e = exp(min(x, 20)) and n = e (e + 2),
// tanh(softplus(x)) = n / (n + 2) and sigmoid(x) = e / (1 + e);
// mish(x) = x n / (n + 2), mish'(x) = T + x (1 - T^2) sigmoid(x) with T = n / (n + 2).
// Eager PyTorch makes 3 passes forward and 6 backward (more in bf16, each converting).
// Built on first use by training/kernels/__init__.py.
#include <torch/extension.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/OpMathType.h>
#include <cmath>

namespace {
constexpr int64_t kGrain = 16384;

// A = float for fp32 and bf16, double for fp64 (at::opmath_type).
template <typename T, typename A = at::opmath_type<T>>
void forward_kernel(const T* in, T* out, int64_t size) {
  at::parallel_for(0, size, kGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      A x = static_cast<A>(in[i]);
      A e = std::exp(std::fmin(x, A(20)));
      A n = e * (e + A(2));
      out[i] = static_cast<T>(x * (n / (n + A(2))));  // ratio first: x up to 3.4e38 stays finite
    }
  });
}

template <typename T, typename A = at::opmath_type<T>>
void backward_kernel(const T* in, const T* grad, T* out, int64_t size) {
  at::parallel_for(0, size, kGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      A x = static_cast<A>(in[i]);
      A e = std::exp(std::fmin(x, A(20)));
      A n = e * (e + A(2));
      A t = n / (n + A(2));
      A s = e / (A(1) + e);
      out[i] = static_cast<T>(static_cast<A>(grad[i]) * (t + x * (A(1) - t * t) * s));
    }
  });
}
}  // namespace

torch::Tensor mish_forward(torch::Tensor x) {
  auto in = x.contiguous();
  auto out = torch::empty_like(in);
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, in.scalar_type(), "mish_forward", [&] {
    forward_kernel<scalar_t>(in.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), in.numel());
  });
  return out;
}

torch::Tensor mish_backward(torch::Tensor x, torch::Tensor grad) {
  auto in = x.contiguous();
  auto g = grad.contiguous();
  auto out = torch::empty_like(in);
  AT_DISPATCH_FLOATING_TYPES_AND(at::kBFloat16, in.scalar_type(), "mish_backward", [&] {
    backward_kernel<scalar_t>(in.data_ptr<scalar_t>(), g.data_ptr<scalar_t>(), out.data_ptr<scalar_t>(), in.numel());
  });
  return out;
}

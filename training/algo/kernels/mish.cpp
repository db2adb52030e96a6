// Mish forward and backward in one pass each, for fp32, fp64 and bf16 CPU tensors, computed
// in fp32 registers (fp64 in fp64) with one exp per element: with e = exp(min(x, 20)) and n = e (e + 2),
// tanh(softplus(x)) = n / (n + 2) and sigmoid(x) = e / (1 + e);
// mish(x) = x n / (n + 2), mish'(x) = T + x (1 - T^2) sigmoid(x) with T = n / (n + 2).
// Eager PyTorch makes 3 passes forward and 6 backward (more in bf16, each converting).
//
// The fp32 and bf16 loops are plain arithmetic (an exp of our own, bf16 as its 16 bits) so
// the compiler vectorizes them whole at the widest width (-mprefer-vector-width=512 on
// AVX-512 machines): on 512x256, one thread, bf16 forward 107 -> 62 us, fp32 72 -> 47 us
// against the libm exp at the compiler's default width.
// Built on first use by training/kernels/__init__.py.
#include <torch/extension.h>
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <cmath>
#include <cstdint>
#include <cstring>

namespace {
constexpr int64_t kGrain = 16384;

inline float from_bits(uint32_t bits) {
  float f;
  std::memcpy(&f, &bits, sizeof f);
  return f;
}

inline uint32_t to_bits(float f) {
  uint32_t bits;
  std::memcpy(&bits, &f, sizeof bits);
  return bits;
}

// bf16 is the top half of an fp32; stores round to nearest even (NaN and inf stay so).
inline float load(const float* p, int64_t i) { return p[i]; }
inline float load(const uint16_t* p, int64_t i) { return from_bits(uint32_t(p[i]) << 16); }
inline void store(float* p, int64_t i, float v) { p[i] = v; }
inline void store(uint16_t* p, int64_t i, float v) {
  uint32_t bits = to_bits(v);
  p[i] = uint16_t((bits + 0x7FFFu + ((bits >> 16) & 1u)) >> 16);
}

// exp(x) on [-87, 20] (inputs clamped there; Mish needs no more): 2^k p(r) with
// r = x - k ln2 (ln2 in two parts), |r| <= ln2 / 2, p the degree-6 Taylor polynomial:
// relative error below 4e-7, as the libm exp in this formula.
inline float exp_clamped(float x) {
  x = std::fmin(std::fmax(x, -87.0f), 20.0f);
  float k = std::floor(x * 1.44269504f + 0.5f);
  float r = x - k * 0.693145752f - k * 1.42860677e-6f;
  float p = 1.0f + r * (1.0f + r * (0.5f + r * (0.166666672f + r * (0.0416666679f +
            r * (0.00833333377f + r * 0.00138888892f)))));
  return p * from_bits(uint32_t(int32_t(k) + 127) << 23);
}

template <typename T>  // T = float or uint16_t (bf16 bits)
void forward_fp32(const T* in, T* out, int64_t size) {
  at::parallel_for(0, size, kGrain, [&](int64_t begin, int64_t end) {
#pragma omp simd
    for (int64_t i = begin; i < end; ++i) {
      float x = load(in, i);
      float e = exp_clamped(x);
      float n = e * (e + 2.0f);
      store(out, i, x * (n / (n + 2.0f)));  // ratio first: x up to 3.4e38 stays finite
    }
  });
}

template <typename T>
void backward_fp32(const T* in, const T* grad, T* out, int64_t size) {
  at::parallel_for(0, size, kGrain, [&](int64_t begin, int64_t end) {
#pragma omp simd
    for (int64_t i = begin; i < end; ++i) {
      float x = load(in, i);
      float e = exp_clamped(x);
      float n = e * (e + 2.0f);
      // One division for both ratios: (n + 2)(1 + e) <= 1.2e26 at the clamp, no overflow.
      float r = 1.0f / ((n + 2.0f) * (1.0f + e));
      float t = n * (1.0f + e) * r;
      float s = e * (n + 2.0f) * r;
      store(out, i, load(grad, i) * (t + x * (1.0f - t * t) * s));
    }
  });
}

void forward_fp64(const double* in, double* out, int64_t size) {
  at::parallel_for(0, size, kGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      double x = in[i];
      double e = std::exp(std::fmin(x, 20.0));
      double n = e * (e + 2.0);
      out[i] = x * (n / (n + 2.0));
    }
  });
}

void backward_fp64(const double* in, const double* grad, double* out, int64_t size) {
  at::parallel_for(0, size, kGrain, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      double x = in[i];
      double e = std::exp(std::fmin(x, 20.0));
      double n = e * (e + 2.0);
      double t = n / (n + 2.0);
      double s = e / (1.0 + e);
      out[i] = grad[i] * (t + x * (1.0 - t * t) * s);
    }
  });
}

template <typename T>
T* data(torch::Tensor& t) { return reinterpret_cast<T*>(t.data_ptr()); }
}  // namespace

torch::Tensor mish_forward(torch::Tensor x) {
  auto in = x.contiguous();
  auto out = torch::empty_like(in);
  switch (in.scalar_type()) {
    case at::kFloat: forward_fp32(data<float>(in), data<float>(out), in.numel()); break;
    case at::kBFloat16: forward_fp32(data<uint16_t>(in), data<uint16_t>(out), in.numel()); break;
    case at::kDouble: forward_fp64(data<double>(in), data<double>(out), in.numel()); break;
    default: TORCH_CHECK(false, "mish_forward: fp32, bf16 or fp64 tensors, got ", in.scalar_type());
  }
  return out;
}

torch::Tensor mish_backward(torch::Tensor x, torch::Tensor grad) {
  auto in = x.contiguous();
  auto g = grad.to(in.scalar_type()).contiguous();
  TORCH_CHECK(g.sizes() == in.sizes(), "mish_backward: grad ", g.sizes(), " against input ", in.sizes());
  auto out = torch::empty_like(in);
  switch (in.scalar_type()) {
    case at::kFloat: backward_fp32(data<float>(in), data<float>(g), data<float>(out), in.numel()); break;
    case at::kBFloat16:
      backward_fp32(data<uint16_t>(in), data<uint16_t>(g), data<uint16_t>(out), in.numel());
      break;
    case at::kDouble: backward_fp64(data<double>(in), data<double>(g), data<double>(out), in.numel()); break;
    default: TORCH_CHECK(false, "mish_backward: fp32, bf16 or fp64 tensors, got ", in.scalar_type());
  }
  return out;
}

namespace {
// Mish as a C++ autograd function: the update calls it ~24 times forward and ~24 times
// backward, and a Python torch.autograd.Function costs Python time on both sides.
struct MishFunction : public torch::autograd::Function<MishFunction> {
  static torch::Tensor forward(torch::autograd::AutogradContext* ctx, torch::Tensor x) {
    ctx->save_for_backward({x});
    return ::mish_forward(x);
  }
  static torch::autograd::variable_list backward(torch::autograd::AutogradContext* ctx,
                                                 torch::autograd::variable_list grads) {
    auto x = ctx->get_saved_variables()[0];
    return {::mish_backward(x, grads[0])};  // qualified: ADL also finds at::mish_backward
  }
};
}  // namespace

torch::Tensor mish_autograd(torch::Tensor x) { return MishFunction::apply(x); }

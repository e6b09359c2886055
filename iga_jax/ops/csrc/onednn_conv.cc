// The decoder's convolutions as XLA FFI custom calls into oneDNN (model.conv_impl "onednn").
//
// Why: XLA:CPU (jaxlib 0.10.2) runs convolutions in Eigen, whose kernel gradient on the narrow
// 96x96 layers reaches 0.25-0.45x of oneDNN's (benchmarks/conv_layers.py, docs/PERFORMANCE.md),
// and no flag routes a convolution to oneDNN. PyTorch's CPU convolutions are oneDNN's;
// these three handlers call the same library straight from the compiled step, with no Python and
// no copies: the XLA buffers are wrapped as oneDNN memories in place.
//
// Layouts are the model's: x [N, H, W, C] (oneDNN "nhwc"), kernel [kh, kw, C, O] ("hwio"),
// y [N, H', W', O], stride 1, `pad` zeros on every side (H' = H + 2 pad - kh + 1). Activations stay
// in that layout (a blocked layout would cost a reorder of every activation); only the small
// kernel is reordered into whatever layout the chosen implementation wants, and back for dw.
//
//   iga_conv_fwd(x, w, b)  -> y         forward: y = conv(x, w) + b, then max(y, 0) if attr relu
//   iga_conv_dx(dy, w)     -> dx        gradient with respect to x
//   iga_conv_dw(x, dy)     -> dw, db    gradients with respect to the kernel and the bias
//
// Beside them, plain loops on the same OpenMP team: the folded x2 layer's phase interleave and its
// transpose (iga_phase_interleave / iga_phase_deinterleave), and a Hadamard-gated layer's gate with
// its gradient, the ReLU's mask and the interleave fused in (iga_gate_fwd / iga_gate_bwd).
//
// The bias (and the ReLU, as a oneDNN post-op) are applied while the output tile is still in
// registers, and the bias gradient is summed in the same pass that computes the kernel
// gradient: each would otherwise be an XLA pass over the whole activation (docs/PERFORMANCE.md,
// docs/history/). The ReLU's backward mask is left to XLA (iga_jax/ops/onednn.py), where it
// fuses into the pass that produces dy, except in a gated layer, where iga_gate_bwd applies it.
//
// Primitives are created once per shape and kept (creation JIT-compiles the kernel; a train
// step calls ~20 of them). The threads are oneDNN's OpenMP team (OMP_NUM_THREADS, else every core).

#include <cstdint>
#include <cstdlib>
#include <cstdio>
#include <cstring>
#include <memory>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;

namespace {

enum Pass : int64_t { kFwd = 0, kDx = 1, kDw = 2 };

struct Shape {
  int64_t n, h, w, c, o, kh, kw, pad;
  int64_t relu = 0;  // forward only: a ReLU post-op
  int64_t oh() const { return h + 2 * pad - kh + 1; }
  int64_t ow() const { return w + 2 * pad - kw + 1; }
};

std::string KeyOf(Pass pass, const Shape& s) {
  char buf[256];
  std::snprintf(buf, sizeof buf, "%ld/%ld,%ld,%ld,%ld/%ld,%ld,%ld/%ld/%ld", (long)pass, (long)s.n, (long)s.h,
                (long)s.w, (long)s.c, (long)s.o, (long)s.kh, (long)s.kw, (long)s.pad, (long)s.relu);
  return buf;
}

dnnl::engine& Engine() {
  static dnnl::engine engine(dnnl::engine::kind::cpu, 0);
  return engine;
}

// One pass at one shape: the primitive, and the kernel layout it wants against the model's hwio.
struct Plan {
  dnnl::primitive prim;
  memory::desc src, dst;  // x and y (or dx, dy): the model's nhwc
  memory::desc bias;      // [o]: the bias (fwd) or its gradient (dw)
  memory::desc wei_impl;  // the implementation's kernel (or kernel-gradient) layout
  memory::desc wei_user;  // hwio
  bool reorder;           // wei_impl != wei_user
  dnnl::reorder wei_reorder;  // hwio -> impl (fwd, dx) or impl -> hwio (dw)
  std::string impl;       // oneDNN's implementation name, for the benchmark's report
};

struct Descs {
  memory::desc src, wei_any, wei_user, dst, bias;
  memory::dims strides, pad;
};

Descs DescsOf(const Shape& s) {
  using tag = memory::format_tag;
  const auto f32 = memory::data_type::f32;
  return {memory::desc({s.n, s.c, s.h, s.w}, f32, tag::nhwc), memory::desc({s.o, s.c, s.kh, s.kw}, f32, tag::any),
          memory::desc({s.o, s.c, s.kh, s.kw}, f32, tag::hwio), memory::desc({s.n, s.o, s.oh(), s.ow()}, f32, tag::nhwc),
          memory::desc({s.o}, f32, tag::a), {1, 1}, {s.pad, s.pad}};
}

dnnl::convolution_forward::primitive_desc FwdDesc(const Descs& d, bool relu) {
  dnnl::primitive_attr attr;
  if (relu) {
    dnnl::post_ops ops;
    ops.append_eltwise(dnnl::algorithm::eltwise_relu, 0.f, 0.f);
    attr.set_post_ops(ops);
  }
  return dnnl::convolution_forward::primitive_desc(Engine(), dnnl::prop_kind::forward_training,
                                                   dnnl::algorithm::convolution_direct, d.src, d.wei_any, d.bias, d.dst,
                                                   d.strides, d.pad, d.pad, attr);
}

std::unique_ptr<Plan> MakePlan(Pass pass, const Shape& s) {
  Descs d = DescsOf(s);
  auto plan = std::make_unique<Plan>();
  plan->src = d.src;
  plan->dst = d.dst;
  plan->wei_user = d.wei_user;
  plan->bias = d.bias;
  auto fwd = FwdDesc(d, s.relu != 0);
  if (pass == kFwd) {
    plan->wei_impl = fwd.weights_desc();
    plan->impl = fwd.impl_info_str();
    plan->prim = dnnl::convolution_forward(fwd);
  } else if (pass == kDx) {
    dnnl::convolution_backward_data::primitive_desc bwd(Engine(), dnnl::algorithm::convolution_direct, d.src,
                                                        d.wei_any, d.dst, d.strides, d.pad, d.pad, fwd);
    plan->wei_impl = bwd.weights_desc();
    plan->impl = bwd.impl_info_str();
    plan->prim = dnnl::convolution_backward_data(bwd);
  } else {
    dnnl::convolution_backward_weights::primitive_desc bwd(Engine(), dnnl::algorithm::convolution_direct, d.src,
                                                           d.wei_any, d.bias, d.dst, d.strides, d.pad, d.pad, fwd);
    plan->wei_impl = bwd.diff_weights_desc();
    plan->impl = bwd.impl_info_str();
    plan->prim = dnnl::convolution_backward_weights(bwd);
  }
  plan->reorder = plan->wei_impl != plan->wei_user;
  if (plan->reorder) {
    plan->wei_reorder = pass == kDw ? dnnl::reorder(dnnl::reorder::primitive_desc(Engine(), plan->wei_impl, Engine(), plan->wei_user))
                                    : dnnl::reorder(dnnl::reorder::primitive_desc(Engine(), plan->wei_user, Engine(), plan->wei_impl));
  }
  return plan;
}

const Plan& GetPlan(Pass pass, const Shape& s) {
  static std::mutex mu;
  static std::unordered_map<std::string, std::unique_ptr<Plan>> plans;
  const std::string key = KeyOf(pass, s);
  std::lock_guard<std::mutex> lock(mu);
  auto it = plans.find(key);
  if (it == plans.end()) it = plans.emplace(key, MakePlan(pass, s)).first;
  return *it->second;
}

// One OpenMP team at a time in this process. Each handler already runs on every core (oneDNN's
// team, or the loops below on the same GNU OpenMP runtime), and XLA may call handlers from several
// threads at once: independent passes of one step, or the devices of a data-parallel step
// (--cpu-devices 2). Two OpenMP teams side by side only oversubscribe the cores, and with two JAX
// devices they hung the step's all-gather (tests/test_scaling.py); serialised, each device's call
// waits for the other's, never for a collective, so nothing can wait in a cycle.
std::mutex& ExecMutex() {
  static std::mutex mu;
  return mu;
}

// Runs `pass` on raw buffers. x/dy/w/y are the model-layout buffers and b the bias (fwd: input;
// dw: the bias gradient, output; dx: unused); which are inputs depends on the pass.
void Run(Pass pass, const Shape& s, float* x, float* w, float* y, float* b) {
  const Plan& plan = GetPlan(pass, s);
  std::lock_guard<std::mutex> lock(ExecMutex());
  dnnl::stream stream(Engine());
  memory src(plan.src, Engine(), x), dst(plan.dst, Engine(), y), wei_user(plan.wei_user, Engine(), w);
  memory wei = plan.reorder ? memory(plan.wei_impl, Engine()) : wei_user;
  if (plan.reorder && pass != kDw) plan.wei_reorder.execute(stream, wei_user, wei);
  if (pass == kFwd) {
    memory bias(plan.bias, Engine(), b);
    plan.prim.execute(stream, {{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, wei}, {DNNL_ARG_BIAS, bias}, {DNNL_ARG_DST, dst}});
  } else if (pass == kDx) {
    plan.prim.execute(stream, {{DNNL_ARG_DIFF_SRC, src}, {DNNL_ARG_WEIGHTS, wei}, {DNNL_ARG_DIFF_DST, dst}});
  } else {
    memory bias(plan.bias, Engine(), b);
    plan.prim.execute(stream, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_WEIGHTS, wei}, {DNNL_ARG_DIFF_BIAS, bias}, {DNNL_ARG_DIFF_DST, dst}});
    if (plan.reorder) plan.wei_reorder.execute(stream, wei, wei_user);
  }
  stream.wait();
}

// The three buffers must be x [n, h, w, c], kernel [kh, kw, c, o] and y [n, oh, ow, o] of one
// convolution: oneDNN reads them through descriptors built from `s` alone, so a mismatch would
// read or write out of bounds instead of failing.
template <typename X, typename W, typename Y>
ffi::Error Check(const Shape& s, const X& xd, const W& wd, const Y& yd) {
  const bool ok = xd[0] == s.n && xd[1] == s.h && xd[2] == s.w && xd[3] == s.c && wd[0] == s.kh && wd[1] == s.kw &&
                  wd[2] == s.c && wd[3] == s.o && yd[0] == s.n && yd[1] == s.oh() && yd[2] == s.ow() && yd[3] == s.o;
  if (s.pad < 0 || s.oh() < 1 || s.ow() < 1) return ffi::Error::InvalidArgument("iga onednn conv: empty output");
  if (!ok) return ffi::Error::InvalidArgument("iga onednn conv: x, kernel and y shapes do not make one convolution");
  return ffi::Error::Success();
}

ffi::Error Guard(Pass pass, const Shape& s, float* x, float* w, float* y, float* b) {
  try {
    Run(pass, s, x, w, y, b);
  } catch (const dnnl::error& e) {
    return ffi::Error::Internal(std::string("iga onednn conv: ") + e.what());
  }
  return ffi::Error::Success();
}

// Rank 4 (rank 1 for the bias) is checked by the FFI's decoding (a rank mismatch is an error, not a crash).
using F32 = ffi::Buffer<ffi::F32, 4>;
using F32Out = ffi::Result<ffi::Buffer<ffi::F32, 4>>;
using Bias = ffi::Buffer<ffi::F32, 1>;
using BiasOut = ffi::Result<ffi::Buffer<ffi::F32, 1>>;

ffi::Error CheckBias(const Shape& s, int64_t len) {
  if (len != s.o) return ffi::Error::InvalidArgument("iga onednn conv: the bias length is not the kernel's output channels");
  return ffi::Error::Success();
}

ffi::Error ConvFwd(F32 x, F32 w, Bias b, F32Out y, int64_t pad, int64_t relu) {
  auto xd = x.dimensions(), wd = w.dimensions();
  Shape s{xd[0], xd[1], xd[2], xd[3], wd[3], wd[0], wd[1], pad, relu != 0};
  if (auto e = Check(s, xd, wd, y->dimensions()); e.failure()) return e;
  if (auto e = CheckBias(s, b.dimensions()[0]); e.failure()) return e;
  return Guard(kFwd, s, x.typed_data(), w.typed_data(), y->typed_data(), b.typed_data());
}

ffi::Error ConvDx(F32 dy, F32 w, F32Out dx, int64_t pad) {
  auto xd = dx->dimensions(), wd = w.dimensions();
  Shape s{xd[0], xd[1], xd[2], xd[3], wd[3], wd[0], wd[1], pad};
  if (auto e = Check(s, xd, wd, dy.dimensions()); e.failure()) return e;
  return Guard(kDx, s, dx->typed_data(), w.typed_data(), dy.typed_data(), nullptr);
}

// IGA_ONEDNN_DW=conv keeps oneDNN's own kernel-gradient convolution for every layer (for A/B runs).
bool DwTapsEnabled() {
  static const bool on = [] {
    const char* v = std::getenv("IGA_ONEDNN_DW");
    return !(v && std::string(v) == "conv");
  }();
  return on;
}

// The kernel gradient of a kh x kw > 1 convolution as one sgemm per tap (measured in docs/history/):
// oneDNN's only kernel-gradient convolution on AVX2 (jit:avx2) ran at ~80 GFLOP/s on these layers,
// half its forward rate. With x and dy copied into one zero-padded [n, h+2p, w+2p, .] row layout
// (dy top-left), output pixel q reads x at q + i (w+2p) + j for tap (i, j), so the tap's gradient is
// x_flat[off:]^T . dy_flat: one long-K GEMM on contiguous rows, no im2col. The bias gradient is
// ones^T . dy. The pad cells of dy are zero, so the rows past a valid pixel add nothing.
std::vector<float>& Scratch(int which) {  // used under ExecMutex only: one set of buffers per process
  static std::vector<float> bufs[3];
  return bufs[which];
}

ffi::Error DwTaps(const Shape& s, const float* x, float* dw, const float* dy, float* db) {
  const int64_t hp = s.h + 2 * s.pad, wp = s.w + 2 * s.pad, oh = s.oh(), ow = s.ow(), c = s.c, o = s.o;
  const int64_t rows = s.n * hp * wp, valid = s.n * oh * ow;
  std::lock_guard<std::mutex> lock(ExecMutex());
  auto& xb = Scratch(0);
  auto& dyb = Scratch(1);
  auto& ones = Scratch(2);
  if (xb.size() < static_cast<size_t>(rows * c)) xb.resize(rows * c);
  if (dyb.size() < static_cast<size_t>(rows * o)) dyb.resize(rows * o);
  if (ones.size() < static_cast<size_t>(valid)) ones.assign(valid, 1.f);
  float* xp = xb.data();
  float* dp = dyb.data();
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < s.n * hp; ++r) {  // padded row r: image r / hp, row r % hp
    const int64_t b = r / hp, i = r % hp, si = i - s.pad;
    float* xr = xp + r * wp * c;
    if (si < 0 || si >= s.h) {
      std::memset(xr, 0, sizeof(float) * wp * c);
    } else {
      std::memset(xr, 0, sizeof(float) * s.pad * c);
      std::memcpy(xr + s.pad * c, x + (b * s.h + si) * s.w * c, sizeof(float) * s.w * c);
      std::memset(xr + (s.pad + s.w) * c, 0, sizeof(float) * s.pad * c);
    }
    float* dr = dp + r * wp * o;
    if (i >= oh) {
      std::memset(dr, 0, sizeof(float) * wp * o);
    } else {
      std::memcpy(dr, dy + (b * oh + i) * ow * o, sizeof(float) * ow * o);
      std::memset(dr + ow * o, 0, sizeof(float) * (wp - ow) * o);
    }
  }
  for (int64_t i = 0; i < s.kh; ++i) {
    for (int64_t j = 0; j < s.kw; ++j) {
      const int64_t off = i * wp + j;
      if (dnnl_sgemm('T', 'N', c, o, rows - off, 1.f, xp + off * c, c, dp, o, 0.f, dw + (i * s.kw + j) * c * o, o) != dnnl_success)
        return ffi::Error::Internal("iga onednn conv: dnnl_sgemm failed in the kernel gradient");
    }
  }
  if (dnnl_sgemm('N', 'N', 1, o, valid, 1.f, ones.data(), valid, dy, o, 0.f, db, o) != dnnl_success)
    return ffi::Error::Internal("iga onednn conv: dnnl_sgemm failed in the bias gradient");
  return ffi::Error::Success();
}

ffi::Error ConvDw(F32 x, F32 dy, F32Out dw, BiasOut db, int64_t pad) {
  auto xd = x.dimensions(), wd = dw->dimensions();
  Shape s{xd[0], xd[1], xd[2], xd[3], wd[3], wd[0], wd[1], pad};
  if (auto e = Check(s, xd, wd, dy.dimensions()); e.failure()) return e;
  if (auto e = CheckBias(s, db->dimensions()[0]); e.failure()) return e;
  if (s.kh * s.kw > 1 && DwTapsEnabled()) return DwTaps(s, x.typed_data(), dw->typed_data(), dy.typed_data(), db->typed_data());
  return Guard(kDw, s, x.typed_data(), dw->typed_data(), dy.typed_data(), db->typed_data());
}

// The folded x2 layer's phase interleave (iga_jax.model._interleave_phases) and its transpose, as
// plain copies of O-float rows on the OpenMP team: XLA:CPU emits the interleave as a concatenate of
// 4 strided slices (and its gradient as 4 pads summed), which computes an index and a select per
// element instead of copying rows.
//   iga_phase_interleave(y [n, h+1, w+1, 4 o]) -> out [n, 2h, 2w, o]: out[2i+a, 2j+c] = y[i+a, j+c, phase 2a+c]
//   iga_phase_deinterleave(d [n, 2h, 2w, o]) -> dy [n, h+1, w+1, 4 o]: the transpose (zeros where no output reads)
// Where the two layouts meet, in floats from the buffer's start (h, w: the low-resolution grid):
// PhaseSource is the o-float row of y that output pixel (b, r, col) reads; PhaseReader is the output
// pixel that reads phase (a, c) of y at (b, p, q), or -1 where none does (the padded border).
inline int64_t PhaseSource(int64_t b, int64_t r, int64_t col, int64_t h, int64_t w, int64_t o) {
  const int64_t a = r % 2, c = col % 2;
  return ((b * (h + 1) + r / 2 + a) * (w + 1) + col / 2 + c) * 4 * o + (2 * a + c) * o;
}

inline int64_t PhaseReader(int64_t b, int64_t p, int64_t q, int64_t a, int64_t c, int64_t h, int64_t w, int64_t o) {
  const int64_t i = p - a, j = q - c;
  if (i < 0 || i >= h || j < 0 || j >= w) return -1;
  return ((b * 2 * h + 2 * i + a) * 2 * w + 2 * j + c) * o;
}

template <typename Y, typename O>
ffi::Error CheckPhases(const Y& yd, const O& od) {
  const bool ok = yd[0] == od[0] && od[1] % 2 == 0 && od[2] % 2 == 0 && yd[1] == od[1] / 2 + 1 && yd[2] == od[2] / 2 + 1 &&
                  yd[3] == 4 * od[3];
  if (!ok) return ffi::Error::InvalidArgument("iga phase interleave: y is not [n, h+1, w+1, 4o] for an [n, 2h, 2w, o] output");
  return ffi::Error::Success();
}

// Both directions of the phase copy: check y [n, h+1, w+1, 4o] against out [n, 2h, 2w, o], then run
// `row_copy(row, h, w, o)` for every row in [0, rows(n, h, w)) on the OpenMP team, one team at a time (ExecMutex).
template <typename Y, typename O, typename Rows, typename RowCopy>
ffi::Error OverPhaseRows(const Y& yd, const O& od, Rows rows, RowCopy row_copy) {
  if (auto e = CheckPhases(yd, od); e.failure()) return e;
  const int64_t h = od[1] / 2, w = od[2] / 2, o = od[3], count = rows(od[0], h, w);
  std::lock_guard<std::mutex> lock(ExecMutex());
#pragma omp parallel for schedule(static)
  for (int64_t row = 0; row < count; ++row) row_copy(row, h, w, o);
  return ffi::Error::Success();
}

ffi::Error PhaseInterleave(F32 y, F32Out out) {
  const float* src = y.typed_data();
  float* dst = out->typed_data();
  return OverPhaseRows(
      y.dimensions(), out->dimensions(), [](int64_t n, int64_t h, int64_t) { return n * 2 * h; },
      [&](int64_t row, int64_t h, int64_t w, int64_t o) {
        const int64_t b = row / (2 * h), r = row % (2 * h);
        for (int64_t col = 0; col < 2 * w; ++col) {
          std::memcpy(dst + (row * 2 * w + col) * o, src + PhaseSource(b, r, col, h, w, o), sizeof(float) * o);
        }
      });
}

ffi::Error PhaseDeinterleave(F32 d, F32Out dy) {
  const float* src = d.typed_data();
  float* dst = dy->typed_data();
  return OverPhaseRows(
      dy->dimensions(), d.dimensions(), [](int64_t n, int64_t h, int64_t) { return n * (h + 1); },
      [&](int64_t row, int64_t h, int64_t w, int64_t o) {
        const int64_t b = row / (h + 1), p = row % (h + 1);
        for (int64_t q = 0; q < w + 1; ++q) {
          for (int64_t a = 0; a < 2; ++a) {
            for (int64_t c = 0; c < 2; ++c) {
              float* to = dst + (row * (w + 1) + q) * 4 * o + (2 * a + c) * o;
              const int64_t from = PhaseReader(b, p, q, a, c, h, w, o);
              if (from < 0) {
                std::memset(to, 0, sizeof(float) * o);
              } else {
                std::memcpy(to, src + from, sizeof(float) * o);
              }
            }
          }
        }
      });
}

// The Hadamard gate of a ReLU'd layer, out = P(y) * g[b] per channel, fused with the x2 layer's
// phase interleave P where it has one (attr phases = 4: y [n, h+1, w+1, 4o] as above; phases = 1:
// y [n, h, w, o] and P the identity), and its backward pass in one sweep:
//   iga_gate_fwd(y, g [n, o]) -> out [n, H, W, o]
//   iga_gate_bwd(d [n, H, W, o], y, g) -> dy, dg [n, o]:  dy = P^T(d * g) masked by y > 0 (y is the
//       ReLU's output, so this is also the ReLU's backward), dg[b] = sum over pixels of d * P(y)
// As XLA passes these were a multiply forward and, backward, a multiply (d * g), a product d * P(y)
// materialised for the gate's dot, the deinterleave and the ReLU's select: about ten reads and writes
// of an activation against three here (docs/history/).
template <typename Y, typename O>
ffi::Error CheckGate(int64_t phases, const Y& yd, const O& od, int64_t gn, int64_t go) {
  if (phases == 4) {
    if (auto e = CheckPhases(yd, od); e.failure()) return e;
  } else if (phases != 1 || yd[0] != od[0] || yd[1] != od[1] || yd[2] != od[2] || yd[3] != od[3]) {
    return ffi::Error::InvalidArgument("iga gate: phases must be 1 (y and out the same shape) or 4 (a phase interleave)");
  }
  if (gn != od[0] || go != od[3]) return ffi::Error::InvalidArgument("iga gate: the gate is not [n, o] for the layer's output");
  return ffi::Error::Success();
}

using Gate = ffi::Buffer<ffi::F32, 2>;
using GateOut = ffi::Result<ffi::Buffer<ffi::F32, 2>>;

ffi::Error GateFwd(F32 y, Gate g, F32Out out, int64_t phases) {
  auto yd = y.dimensions(), od = out->dimensions();
  if (auto e = CheckGate(phases, yd, od, g.dimensions()[0], g.dimensions()[1]); e.failure()) return e;
  const int64_t n = od[0], oh = od[1], ow = od[2], o = od[3];
  const float* src = y.typed_data();
  const float* gate = g.typed_data();
  float* dst = out->typed_data();
  std::lock_guard<std::mutex> lock(ExecMutex());  // one OpenMP team at a time (ExecMutex)
#pragma omp parallel for schedule(static)
  for (int64_t row = 0; row < n * oh; ++row) {
    const int64_t b = row / oh, r = row % oh;
    const float* gb = gate + b * o;
    for (int64_t col = 0; col < ow; ++col) {
      const float* s = src + (phases == 1 ? (row * ow + col) * o : PhaseSource(b, r, col, oh / 2, ow / 2, o));
      float* t = dst + (row * ow + col) * o;
#pragma omp simd
      for (int64_t k = 0; k < o; ++k) t[k] = s[k] * gb[k];
    }
  }
  return ffi::Error::Success();
}

ffi::Error GateBwd(F32 d, F32 y, Gate g, F32Out dy, GateOut dg, int64_t phases) {
  auto od = d.dimensions(), yd = y.dimensions();
  if (auto e = CheckGate(phases, yd, od, g.dimensions()[0], g.dimensions()[1]); e.failure()) return e;
  auto dyd = dy->dimensions();
  if (dyd[0] != yd[0] || dyd[1] != yd[1] || dyd[2] != yd[2] || dyd[3] != yd[3] || dg->dimensions()[0] != od[0] ||
      dg->dimensions()[1] != od[3])
    return ffi::Error::InvalidArgument("iga gate: the gradients' shapes are not y's and the gate's");
  const int64_t n = od[0], oh = od[1], ow = od[2], o = od[3], yh = yd[1], yw = yd[2];
  const float* dout = d.typed_data();
  const float* act = y.typed_data();
  const float* gate = g.typed_data();
  float* dact = dy->typed_data();
  float* dgate = dg->typed_data();
  // One image per iteration: each image's gate gradient is summed by one thread, in a fixed order:
  // in float along one row of y (<= 4 (w+1) terms per channel, like a dot's block), rows in double.
  std::lock_guard<std::mutex> lock(ExecMutex());  // one OpenMP team at a time (ExecMutex)
#pragma omp parallel for schedule(static)
  for (int64_t b = 0; b < n; ++b) {
    const float* gb = gate + b * o;
    std::vector<double> total(o, 0.0);
    std::vector<float> row_sum(o);
    float* acc = row_sum.data();
    for (int64_t p = 0; p < yh; ++p) {
      for (int64_t k = 0; k < o; ++k) acc[k] = 0.f;
      for (int64_t q = 0; q < yw; ++q) {
        for (int64_t ph = 0; ph < phases; ++ph) {
          const int64_t at = ((b * yh + p) * yw + q) * phases * o + ph * o;
          const int64_t from = phases == 1 ? at : PhaseReader(b, p, q, ph / 2, ph % 2, oh / 2, ow / 2, o);
          float* t = dact + at;
          if (from < 0) {  // no output reads this phase here
            std::memset(t, 0, sizeof(float) * o);
            continue;
          }
          const float* s = dout + from;
          const float* v = act + at;
#pragma omp simd
          for (int64_t k = 0; k < o; ++k) {
            acc[k] += s[k] * v[k];
            // A select, not a multiply by 0/1: where d*g is inf or NaN under the mask it gives 0, as
            // XLA's ReLU gradient does. Computed unconditionally so that it stays branch-free and
            // vectorises (with -fno-trapping-math: a compare and an and).
            const float dg_k = s[k] * gb[k];
            t[k] = v[k] > 0.f ? dg_k : 0.f;
          }
        }
      }
      for (int64_t k = 0; k < o; ++k) total[k] += acc[k];
    }
    for (int64_t k = 0; k < o; ++k) dgate[b * o + k] = static_cast<float>(total[k]);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(IgaGateFwd, GateFwd, ffi::Ffi::Bind().Arg<F32>().Arg<Gate>().Ret<F32>().Attr<int64_t>("phases"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(IgaGateBwd, GateBwd,
                              ffi::Ffi::Bind().Arg<F32>().Arg<F32>().Arg<Gate>().Ret<F32>().Ret<Gate>().Attr<int64_t>("phases"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(IgaPhaseInterleave, PhaseInterleave, ffi::Ffi::Bind().Arg<F32>().Ret<F32>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(IgaPhaseDeinterleave, PhaseDeinterleave, ffi::Ffi::Bind().Arg<F32>().Ret<F32>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(IgaConvFwd, ConvFwd,
                              ffi::Ffi::Bind().Arg<F32>().Arg<F32>().Arg<Bias>().Ret<F32>().Attr<int64_t>("pad").Attr<int64_t>("relu"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(IgaConvDx, ConvDx,
                              ffi::Ffi::Bind().Arg<F32>().Arg<F32>().Ret<F32>().Attr<int64_t>("pad"));
XLA_FFI_DEFINE_HANDLER_SYMBOL(IgaConvDw, ConvDw,
                              ffi::Ffi::Bind().Arg<F32>().Arg<F32>().Ret<F32>().Ret<Bias>().Attr<int64_t>("pad"));

// The implementation oneDNN picked for a pass at a shape ("" if it cannot make one): for the benchmark.
extern "C" int iga_onednn_impl(int64_t pass, int64_t n, int64_t h, int64_t w, int64_t c, int64_t o, int64_t kh,
                               int64_t kw, int64_t pad, char* out, int64_t out_len) {
  try {
    const Plan& plan = GetPlan(static_cast<Pass>(pass), Shape{n, h, w, c, o, kh, kw, pad});
    std::snprintf(out, out_len, "%s", plan.impl.c_str());
    return 0;
  } catch (const dnnl::error& e) {
    std::snprintf(out, out_len, "%s", e.what());
    return 1;
  }
}

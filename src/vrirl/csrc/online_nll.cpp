// The fused likelihood (eq. 11) and Q's forward pass of a tanh network on the factored
// affine path, in C++.
//
// online_nll: the same algorithm as vrirl.factored._online_frames, share by share: a frame's
// actions go through the network in tiles; each tile is forwarded, its logits
// s = b q + log pi0 are weighed by exp(s - m) against the running maximum m of the frame's
// logits (the online softmax: the frame's accumulators are rescaled by exp(m_old - m) when m
// grows and divided by sum exp(s - m) at the frame's end) and backpropagated at once; the
// -b onehot(a_t) term is one batch of the taken pairs after the frames. Where a frame's
// actions fit one share's tile (256 actions: vrirl jigsaws evaluate), blocks of whole frames
// instead, as in vrirl.factored._kept_tanh_nll: each frame's softmax is exact within its
// block and the block is backpropagated at once. forward_q: Q alone, in the tiles of
// vrirl.factored._tile_bounds. The products are ATen calls on buffers allocated once per
// share; tanh, its derivative, the output layer's gradient and the bias sums are fused loops
// over the tile while it is in cache. The shares run on threads of their own, one intra-op
// thread each, with the GIL released for the whole call; their sums are added in share
// order, so the result does not depend on the threads' timing.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <limits>
#include <thread>
#include <tuple>
#include <utility>
#include <vector>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

namespace {

using at::Tensor;

// tanh as a rational function (odd degree-13 over even degree-6 polynomial, clamped to
// |x| <= 7.9; within 4e-7 of tanh): a loop of it vectorises, unlike a call to a library.
constexpr float kTanhLim = 7.90531110763549805f;
constexpr float kAlpha[7] = {4.89352455891786e-03f, 6.37261928875436e-04f,
                             1.48572235717979e-05f, 5.12229709037114e-08f,
                             -8.60467152213735e-11f, 2.00018790482477e-13f,
                             -2.76076847742355e-16f};
constexpr float kBeta[4] = {4.89352518554385e-03f, 2.26843463243900e-03f,
                            1.18534705686654e-04f, 1.19825839466702e-06f};

inline float tanh_f(float v) {
  const float x = std::min(std::max(v, -kTanhLim), kTanhLim);
  const float x2 = x * x;
  float p = kAlpha[6];
  for (int k = 5; k >= 0; --k) p = p * x2 + kAlpha[k];
  float q = kBeta[3];
  for (int k = 2; k >= 0; --k) q = q * x2 + kBeta[k];
  return std::abs(v) < 0.0004f ? v : p * x / q;
}

#if defined(__AVX512F__)
// The same on 16 lanes, the division by one Newton step from rcp14 (~2^-28 relative); the
// clamps take their operands in the order that lets NaN through, as torch.tanh does.
inline __m512 tanh16(__m512 v) {
  const __m512 lim = _mm512_set1_ps(kTanhLim);
  const __m512 x = _mm512_min_ps(lim, _mm512_max_ps(_mm512_set1_ps(-kTanhLim), v));
  const __m512 x2 = _mm512_mul_ps(x, x);
  __m512 p = _mm512_set1_ps(kAlpha[6]);
  for (int k = 5; k >= 0; --k) p = _mm512_fmadd_ps(p, x2, _mm512_set1_ps(kAlpha[k]));
  p = _mm512_mul_ps(p, x);
  __m512 q = _mm512_set1_ps(kBeta[3]);
  for (int k = 2; k >= 0; --k) q = _mm512_fmadd_ps(q, x2, _mm512_set1_ps(kBeta[k]));
  __m512 r = _mm512_rcp14_ps(q);
  r = _mm512_mul_ps(r, _mm512_fnmadd_ps(q, r, _mm512_set1_ps(2.0f)));
  const __mmask16 tiny = _mm512_cmp_ps_mask(_mm512_abs_ps(v), _mm512_set1_ps(0.0004f), _CMP_LT_OQ);
  return _mm512_mask_blend_ps(tiny, _mm512_mul_ps(p, r), v);
}
#endif

// out[j] = tanh(x[j] + y[j]) over one row: a layer's pre-activation and its bias (or the
// first layer's two parts), summed and activated in one pass.
inline void add_tanh_row(const float* x, const float* y, float* out, int64_t w) {
#if defined(__AVX512F__)
  int64_t j = 0;
  for (; j + 16 <= w; j += 16)
    _mm512_storeu_ps(out + j, tanh16(_mm512_add_ps(_mm512_loadu_ps(x + j), _mm512_loadu_ps(y + j))));
  if (j < w) {
    const __mmask16 k = static_cast<__mmask16>((1u << (w - j)) - 1u);
    const __m512 v = _mm512_add_ps(_mm512_maskz_loadu_ps(k, x + j), _mm512_maskz_loadu_ps(k, y + j));
    _mm512_mask_storeu_ps(out + j, k, tanh16(v));
  }
#else
  // ivdep: called in place (out == x), which defeats the compiler's overlap check, and an
  // element-wise pass has no dependence between iterations; so it vectorises (AVX2).
#pragma GCC ivdep
  for (int64_t j = 0; j < w; ++j) out[j] = tanh_f(x[j] + y[j]);
#endif
}

// out[j] = tanh(a[j] + sum_r u[r * stride] w1u[r, j]): the first layer of one (frame, action)
// pair from the action's m offset coordinates (c = u w1u computed in registers, so no row of
// the [A, H1] c, which outgrows the L2 cache, is read).
inline void offset_tanh_row(const float* a, const float* u, int64_t stride, const float* w1u,
                            int64_t m, float* out, int64_t w) {
#if defined(__AVX512F__)
  for (int64_t j = 0; j < w; j += 16) {
    const __mmask16 k = w - j >= 16 ? static_cast<__mmask16>(0xFFFF)
                                    : static_cast<__mmask16>((1u << (w - j)) - 1u);
    __m512 acc = _mm512_maskz_loadu_ps(k, a + j);
    for (int64_t r = 0; r < m; ++r)
      acc = _mm512_fmadd_ps(_mm512_set1_ps(u[r * stride]), _mm512_maskz_loadu_ps(k, w1u + r * w + j),
                            acc);
    _mm512_mask_storeu_ps(out + j, k, tanh16(acc));
  }
#else
  // The sum a row of w1u at a time, then tanh over the row: unit-stride passes that
  // vectorise, where a sum over r inside the loop over j did not.
  for (int64_t j = 0; j < w; ++j) out[j] = a[j];
  for (int64_t r = 0; r < m; ++r) {
    const float ur = u[r * stride];
    const float* row = w1u + r * w;
#pragma GCC ivdep
    for (int64_t j = 0; j < w; ++j) out[j] += ur * row[j];
  }
#pragma GCC ivdep
  for (int64_t j = 0; j < w; ++j) out[j] = tanh_f(out[j]);
#endif
}

inline float dot_row(const float* x, const float* y, int64_t w) {
#if defined(__AVX512F__)
  __m512 acc = _mm512_setzero_ps();
  int64_t j = 0;
  for (; j + 16 <= w; j += 16)
    acc = _mm512_fmadd_ps(_mm512_loadu_ps(x + j), _mm512_loadu_ps(y + j), acc);
  if (j < w) {
    const __mmask16 k = static_cast<__mmask16>((1u << (w - j)) - 1u);
    acc = _mm512_fmadd_ps(_mm512_maskz_loadu_ps(k, x + j), _mm512_maskz_loadu_ps(k, y + j), acc);
  }
  return _mm512_reduce_add_ps(acc);
#else
  float acc = 0.0f;
  for (int64_t j = 0; j < w; ++j) acc += x[j] * y[j];
  return acc;
#endif
}

// The output layer's backward through the last tanh, in one pass over the tile's rows:
// gz[i, j] = g[i] w[j] (1 - h[i, j]^2), w's gradient += g[i] h[i, j], b_out's += g[i], and
// the last hidden bias's gradient colsum[j] += gz[i, j] (when given).
void out_grad(const float* g, const float* w, const float* h, float* gz, float* gw, float* gb,
              float* colsum, int64_t n, int64_t width) {
  float g_sum = 0.0f;
  for (int64_t i = 0; i < n; ++i) {
    const float gi = g[i];
    const float* hi = h + i * width;
    float* gzi = gz + i * width;
    g_sum += gi;
    for (int64_t j = 0; j < width; ++j) {
      gw[j] += gi * hi[j];
      gzi[j] = gi * w[j] * (1.0f - hi[j] * hi[j]);
    }
    if (colsum != nullptr)
      for (int64_t j = 0; j < width; ++j) colsum[j] += gzi[j];
  }
  gb[0] += g_sum;
}

// gz *= 1 - h^2 (tanh's derivative from its output), and colsum[j] += gz[i, j] when given.
void tanh_bw(float* gz, const float* h, float* colsum, int64_t n, int64_t width) {
  for (int64_t i = 0; i < n; ++i) {
    float* gzi = gz + i * width;
    const float* hi = h + i * width;
    for (int64_t j = 0; j < width; ++j) gzi[j] *= 1.0f - hi[j] * hi[j];
    if (colsum != nullptr)
      for (int64_t j = 0; j < width; ++j) colsum[j] += gzi[j];
  }
}

struct Inputs {
  Tensor a, u1t, c, w1u, actions, beta_t;
  c10::optional<Tensor> log_pi0;
  std::vector<Tensor> params;
  int64_t rows;
  bool need_grad;
};

struct ShareOut {
  double loss = 0.0, q_sum = 0.0, q2_sum = 0.0, g_beta = 0.0;
  Tensor gw1;
  std::vector<Tensor> gp;
};

// Views of one flat buffer shaped like ``like`` (one rescale or one add covers them all).
std::vector<Tensor> views_of(const Tensor& flat, const std::vector<Tensor>& like) {
  std::vector<Tensor> out;
  int64_t at_ = 0;
  for (const auto& t : like) {
    out.push_back(flat.narrow(0, at_, t.numel()).view(t.sizes()));
    at_ += t.numel();
  }
  return out;
}

// A tile's workspaces for ``rows`` pairs: each hidden layer's outputs [rows, width] (the
// first layer's width h1, then the later layers' weights' rows) and, with ``grads``, two
// flat gradient buffers of rows * the widest layer.
struct Workspace {
  std::vector<Tensor> hs, bufs;
};

Workspace workspace(const at::TensorOptions& opts, int64_t h1, const std::vector<Tensor>& p,
                    int64_t rows, bool grads) {
  std::vector<int64_t> widths{h1};
  for (size_t k = 0; k + 1 < p.size() / 2; ++k) widths.push_back(p[2 * k].size(0));
  const int64_t max_w = *std::max_element(widths.begin(), widths.end());
  Workspace ws;
  for (int64_t w : widths) ws.hs.push_back(at::empty({rows, w}, opts));
  if (grads) ws.bufs = {at::empty({rows * max_w}, opts), at::empty({rows * max_w}, opts)};
  return ws;
}

// Zeros shaped like ``p`` as views of one flat buffer: (flat, views).
std::pair<Tensor, std::vector<Tensor>> flat_zeros(const std::vector<Tensor>& p,
                                                  const at::TensorOptions& opts) {
  int64_t numel = 0;
  for (const auto& t : p) numel += t.numel();
  Tensor flat = at::zeros({numel}, opts);
  return {flat, views_of(flat, p)};
}

// The later layers over one tile: hs[0] holds tanh(z1); hs[k + 1] = tanh(hs[k] W_k^T + b_k),
// the bias added in the tanh's pass; then q = h_last w_out + b_out, row by row while the
// row is in cache.
void tanh_layers(std::vector<Tensor>& hs, const std::vector<Tensor>& p, float* q) {
  const size_t n_hidden = hs.size() - 1;
  const int64_t n = hs[0].size(0);
  for (size_t k = 0; k < n_hidden; ++k) {
    at::mm_out(hs[k + 1], hs[k], p[2 * k].t());
    const int64_t w = hs[k + 1].size(1);
    float* h = hs[k + 1].data_ptr<float>();
    const float* b = p[2 * k + 1].data_ptr<float>();
    for (int64_t i = 0; i < n; ++i) add_tanh_row(h + i * w, b, h + i * w, w);
  }
  if (q == nullptr) return;
  const int64_t w = hs.back().size(1);
  const float* h = hs.back().data_ptr<float>();
  const float* w_out = p[2 * n_hidden].data_ptr<float>();
  const float b_out = p[2 * n_hidden + 1].data_ptr<float>()[0];
  for (int64_t i = 0; i < n; ++i) q[i] = dot_row(h + i * w, w_out, w) + b_out;
}

// The tile of frames [b0, b0 + nf) x actions [j0, j0 + na) from the first layer's two
// parts: tanh(a[f] + c[j]) and the later layers in the workspace's first nf * na rows, Q
// into q (row-major [nf, na]). Returns the tile's views of the layers' outputs.
std::vector<Tensor> forward_tile(Workspace& ws, const float* a, const float* c, int64_t h1,
                                 const std::vector<Tensor>& p, int64_t b0, int64_t nf,
                                 int64_t j0, int64_t na, float* q) {
  std::vector<Tensor> hs;
  for (auto& h : ws.hs) hs.push_back(h.narrow(0, 0, nf * na));
  float* h0 = hs[0].data_ptr<float>();
  for (int64_t f = 0; f < nf; ++f)
    for (int64_t j = 0; j < na; ++j)
      add_tanh_row(a + (b0 + f) * h1, c + (j0 + j) * h1, h0 + (f * na + j) * h1, h1);
  tanh_layers(hs, p, q);
  return hs;
}

// A frame's sums over its n actions, in double, from its softmax weights e = exp(s - m)
// and its Q: z = sum e (the normaliser), sum e q (for E_p[q]), sum q and sum q^2.
struct FrameSums {
  double z = 0.0, eq = 0.0, q = 0.0, q2 = 0.0;
};

FrameSums frame_sums(const float* e, const float* q, int64_t n) {
  FrameSums out;
  for (int64_t i = 0; i < n; ++i) {
    out.z += e[i];
    out.eq += static_cast<double>(e[i]) * q[i];
    out.q += q[i];
    out.q2 += static_cast<double>(q[i]) * q[i];
  }
  return out;
}

// Backpropagate g = dL/dq [n] of one tile from its kept outputs hs, accumulating the later
// layers' gradients into gp; returns dL/dz1 [n, H1] (in one of the workspaces bufs).
Tensor tile_grads(const Tensor& g, const std::vector<Tensor>& hs, const std::vector<Tensor>& p,
                  std::vector<Tensor>& bufs, std::vector<Tensor>& gp) {
  const int64_t n = g.size(0);
  const size_t n_hidden = hs.size() - 1;
  const Tensor& h_last = hs.back();
  const int64_t w_last = h_last.size(1);
  Tensor gz = bufs[0].narrow(0, 0, n * w_last).view({n, w_last});
  float* bias_acc = n_hidden > 0 ? gp[2 * n_hidden - 1].data_ptr<float>() : nullptr;
  out_grad(g.data_ptr<float>(), p[2 * n_hidden].data_ptr<float>(), h_last.data_ptr<float>(),
           gz.data_ptr<float>(), gp[2 * n_hidden].data_ptr<float>(),
           gp[2 * n_hidden + 1].data_ptr<float>(), bias_acc, n, w_last);
  for (size_t kk = n_hidden; kk-- > 0;) {
    gp[2 * kk].addmm_(gz.t(), hs[kk]);
    const int64_t w = hs[kk].size(1);
    Tensor g_prev = bufs[(n_hidden - kk) % 2].narrow(0, 0, n * w).view({n, w});
    at::mm_out(g_prev, gz, p[2 * kk]);
    float* acc = kk > 0 ? gp[2 * kk - 1].data_ptr<float>() : nullptr;
    tanh_bw(g_prev.data_ptr<float>(), hs[kk].data_ptr<float>(), acc, n, w);
    gz = g_prev;
  }
  return gz;
}

// One share of frames [f0, f1): the loop of _online_frames. Writes ga's rows of the share.
void run_share(const Inputs& in, int64_t f0, int64_t f1, Tensor ga, ShareOut& out) {
  at::NoGradGuard no_grad;
  const auto& p = in.params;
  const int64_t n_actions = in.c.size(0), h1 = in.c.size(1), m1 = in.u1t.size(0);
  const int64_t n_tiles = (n_actions + std::max<int64_t>(1, in.rows) - 1) /
                          std::max<int64_t>(1, in.rows);
  const int64_t af = (n_actions + n_tiles - 1) / n_tiles;  // even tiles: no short last one
  const auto opts = in.a.options();
  Workspace ws = workspace(opts, h1, p, af, true);
  std::vector<Tensor>& hs_buf = ws.hs;
  std::vector<Tensor>& bufs = ws.bufs;
  Tensor gw1 = at::zeros({m1, h1}, opts);
  Tensor q = at::empty({n_actions}, opts), s = at::empty({n_actions}, opts);
  Tensor e = at::empty({n_actions}, opts), g_buf = at::empty({af}, opts);
  std::vector<Tensor> like(p.begin(), p.end());
  like.push_back(gw1);
  auto [acc_flat, acc] = flat_zeros(like, opts);
  Tensor acc_w1 = acc.back();
  std::vector<Tensor> acc_p(acc.begin(), acc.end() - 1);
  auto [gp_flat, gp] = flat_zeros(p, opts);
  Tensor gp_head = acc_flat.narrow(0, 0, gp_flat.numel());
  float* acc_ptr = acc_flat.data_ptr<float>();
  const int64_t acc_numel = acc_flat.numel();
  const float beta = in.beta_t.item<float>();
  const float* pi0 = in.log_pi0.has_value() ? in.log_pi0->data_ptr<float>() : nullptr;
  const float* a_ptr = in.a.data_ptr<float>();
  const float* c_ptr = in.c.data_ptr<float>();
  const float* u_ptr = in.u1t.data_ptr<float>();
  const float* w1u_ptr = in.w1u.data_ptr<float>();
  // A few offset coordinates (6 on the surgical physics): c's rows from them, in registers.
  const bool from_u = m1 - 1 <= 16;
  const int64_t* act = in.actions.data_ptr<int64_t>();
  float* q_ptr = q.data_ptr<float>();
  float* s_ptr = s.data_ptr<float>();
  const float* e_ptr = e.data_ptr<float>();
  const float inf = std::numeric_limits<float>::infinity();
  // Each tile's views, made once: no tensor is created per tile in the loop below.
  struct Tile {
    int64_t j0, n;
    std::vector<Tensor> hs;
    Tensor g, u1t;
  };
  std::vector<Tile> tiles;
  for (int64_t j0 = 0; j0 < n_actions; j0 += af) {
    const int64_t n = std::min(af, n_actions - j0);
    Tile t{j0, n, {}, g_buf.narrow(0, 0, n), in.u1t.narrow(1, j0, n)};
    for (auto& h : hs_buf) t.hs.push_back(h.narrow(0, 0, n));
    tiles.push_back(std::move(t));
  }
  float* g_ptr = g_buf.data_ptr<float>();
  for (int64_t f = f0; f < f1; ++f) {
    float m = -inf;
    acc_flat.zero_();
    for (auto& t : tiles) {
      const int64_t j0 = t.j0, n = t.n;
      float* h0 = t.hs[0].data_ptr<float>();
      if (from_u)
        for (int64_t i = 0; i < n; ++i)
          offset_tanh_row(a_ptr + f * h1, u_ptr + j0 + i, n_actions, w1u_ptr, m1 - 1, h0 + i * h1, h1);
      else
        for (int64_t i = 0; i < n; ++i)
          add_tanh_row(a_ptr + f * h1, c_ptr + (j0 + i) * h1, h0 + i * h1, h1);
      tanh_layers(t.hs, p, q_ptr + j0);
      // The tile's logits and their maximum (NaN propagates, as in torch.max).
      float m_t = -inf;
      bool nan = false;
      for (int64_t i = j0; i < j0 + n; ++i) {
        const float v = q_ptr[i] * beta + (pi0 != nullptr ? pi0[i] : 0.0f);
        s_ptr[i] = v;
        m_t = std::max(m_t, v);
        nan |= v != v;
      }
      if (nan) m_t = std::numeric_limits<float>::quiet_NaN();
      if (!in.need_grad) continue;
      if (!(m_t <= m)) {  // a new maximum (or NaN, which then propagates)
        if (m > -inf) {
          const float r = static_cast<float>(std::exp(static_cast<double>(m) - m_t));
          for (int64_t i = 0; i < acc_numel; ++i) acc_ptr[i] *= r;
        }
        m = m_t;
      }
      for (int64_t i = 0; i < n; ++i) g_ptr[i] = s_ptr[j0 + i] - m;
      t.g.exp_();
      for (int64_t i = 0; i < n; ++i) g_ptr[i] *= beta;  // b exp(s - m), unnormalised
      Tensor gz1 = tile_grads(t.g, t.hs, p, bufs, acc_p);
      acc_w1.addmm_(t.u1t, gz1);
    }
    const int64_t taken = act[f];
    if (!in.need_grad) {
      m = -inf;
      bool nan = false;
      for (int64_t i = 0; i < n_actions; ++i) {
        m = std::max(m, s_ptr[i]);
        nan |= s_ptr[i] != s_ptr[i];
      }
      if (nan) m = std::numeric_limits<float>::quiet_NaN();
    }
    float* e_w = e.data_ptr<float>();
    for (int64_t i = 0; i < n_actions; ++i) e_w[i] = s_ptr[i] - m;
    e.exp_();  // under the final m
    const FrameSums sums = frame_sums(e_ptr, q_ptr, n_actions);
    out.loss += m + std::log(sums.z) - s_ptr[taken];
    out.q_sum += sums.q;
    out.q2_sum += sums.q2;
    if (in.need_grad) {
      const double inv = 1.0 / sums.z;
      gp_flat.add_(gp_head, inv);
      ga.select(0, f - f0).add_(acc_w1.select(0, m1 - 1), inv);
      gw1.add_(acc_w1, inv);
      // d/db of eq. 11: E_p[q_t] - q[t, a_t].
      out.g_beta += sums.eq * inv - q_ptr[taken];
    }
  }
  if (in.need_grad) {
    // The -b onehot(a_t) term: the taken pairs as tiles of their own.
    for (int64_t i0 = f0; i0 < f1; i0 += af) {
      const int64_t n = std::min(af, f1 - i0);
      std::vector<Tensor> hs;
      for (auto& h : hs_buf) hs.push_back(h.narrow(0, 0, n));
      float* h0 = hs[0].data_ptr<float>();
      for (int64_t r = 0; r < n; ++r) {
        if (from_u)
          offset_tanh_row(a_ptr + (i0 + r) * h1, u_ptr + act[i0 + r], n_actions, w1u_ptr, m1 - 1,
                          h0 + r * h1, h1);
        else
          add_tanh_row(a_ptr + (i0 + r) * h1, c_ptr + act[i0 + r] * h1, h0 + r * h1, h1);
      }
      tanh_layers(hs, p, nullptr);
      Tensor g = g_buf.narrow(0, 0, n).fill_(-beta);
      Tensor gz1 = tile_grads(g, hs, p, bufs, gp);
      ga.narrow(0, i0 - f0, n).add_(gz1);
      gw1.addmm_(in.u1t.index_select(1, in.actions.narrow(0, i0, n)), gz1);
    }
  }
  out.gw1 = gw1;
  out.gp = gp;
}


// One share of frames [f0, f1) when a frame's actions fit one tile (n_actions <= rows): the
// loop of vrirl.factored._kept_tanh_nll. Blocks of rows / n_actions whole frames go through
// the network as one tile, so the products run on rows * H and each frame's softmax is
// exact within its block (no running maximum); the block is backpropagated at once from
// dL/dq = b (p - onehot(a_t)). dL/dc is summed over the share's frames per action and
// multiplied by u1t once at the end. Writes ga's rows of the share.
void run_share_kept(const Inputs& in, int64_t f0, int64_t f1, Tensor ga, ShareOut& out) {
  at::NoGradGuard no_grad;
  const auto& p = in.params;
  const int64_t n_actions = in.c.size(0), h1 = in.c.size(1);
  const int64_t bf = std::max<int64_t>(1, in.rows / n_actions);  // frames per block
  const int64_t block = std::max<int64_t>(1, std::min(bf, f1 - f0)) * n_actions;
  const auto opts = in.a.options();
  Workspace ws = workspace(opts, h1, p, block, in.need_grad);
  Tensor q = at::empty({block}, opts), g_buf = at::empty({block}, opts);
  auto [gp_flat, gp] = flat_zeros(p, opts);
  Tensor gc = at::zeros({n_actions, h1}, opts);  // dL/dc, summed over the share's frames
  const float beta = in.beta_t.item<float>();
  const float* pi0 = in.log_pi0.has_value() ? in.log_pi0->data_ptr<float>() : nullptr;
  const float* a_ptr = in.a.data_ptr<float>();
  const float* c_ptr = in.c.data_ptr<float>();
  const int64_t* act = in.actions.data_ptr<int64_t>();
  float* q_ptr = q.data_ptr<float>();
  float* g_ptr = g_buf.data_ptr<float>();
  float* gc_ptr = gc.data_ptr<float>();
  float* ga_ptr = ga.data_ptr<float>();
  const float inf = std::numeric_limits<float>::infinity();
  std::vector<float> ms(bf);
  for (int64_t b0 = f0; b0 < f1; b0 += bf) {
    const int64_t nf = std::min(bf, f1 - b0), n = nf * n_actions;
    std::vector<Tensor> hs = forward_tile(ws, a_ptr, c_ptr, h1, p, b0, nf, 0, n_actions, q_ptr);
    // Each frame's logits s = b q + log pi0 and their maximum m; s - m into g's buffer.
    for (int64_t f = 0; f < nf; ++f) {
      const float* qf = q_ptr + f * n_actions;
      float* gf = g_ptr + f * n_actions;
      float m = -inf;
      bool nan = false;
      for (int64_t j = 0; j < n_actions; ++j) {
        const float v = qf[j] * beta + (pi0 != nullptr ? pi0[j] : 0.0f);
        gf[j] = v;
        m = std::max(m, v);
        nan |= v != v;
      }
      ms[f] = nan ? std::numeric_limits<float>::quiet_NaN() : m;
      for (int64_t j = 0; j < n_actions; ++j) gf[j] -= ms[f];
    }
    Tensor g = g_buf.narrow(0, 0, n);
    g.exp_();  // exp(s - m): each frame's unnormalised softmax
    for (int64_t f = 0; f < nf; ++f) {
      const float* qf = q_ptr + f * n_actions;
      float* gf = g_ptr + f * n_actions;
      const int64_t taken = act[b0 + f];
      const FrameSums sums = frame_sums(gf, qf, n_actions);
      const float s_taken = qf[taken] * beta + (pi0 != nullptr ? pi0[taken] : 0.0f);
      out.loss += ms[f] + std::log(sums.z) - s_taken;
      out.q_sum += sums.q;
      out.q2_sum += sums.q2;
      if (!in.need_grad) continue;
      const double inv = 1.0 / sums.z;
      // d/db of eq. 11: E_p[q_t] - q[t, a_t].
      out.g_beta += sums.eq * inv - qf[taken];
      const float scale = static_cast<float>(beta * inv);
      for (int64_t j = 0; j < n_actions; ++j) gf[j] *= scale;  // b p
      gf[taken] -= beta;                                       // - b onehot(a_t)
    }
    if (!in.need_grad) continue;
    Tensor gz1 = tile_grads(g, hs, p, ws.bufs, gp);
    const float* gz = gz1.data_ptr<float>();
    // ga[f] is the sum over the frame's actions, gc[j] over the frames: one pass.
    for (int64_t f = 0; f < nf; ++f) {
      float* gaf = ga_ptr + (b0 - f0 + f) * h1;
      for (int64_t j = 0; j < n_actions; ++j) {
        const float* row = gz + (f * n_actions + j) * h1;
        float* gcj = gc_ptr + j * h1;
        for (int64_t k = 0; k < h1; ++k) {
          gaf[k] += row[k];
          gcj[k] += row[k];
        }
      }
    }
  }
  // (dL/d(w1 gt^T))^T with its spare ones row, as run_share returns it.
  out.gw1 = at::mm(in.u1t, gc);
  out.gp = gp;
}

// One share of Q's forward pass (no likelihood): q[f, j] for frames [f0, f1), in tiles of
// at most ``rows`` pairs cut as vrirl.factored._tile_bounds cuts them (whole frames per
// tile where a frame's actions fit one).
void run_share_q(const Tensor& a, const Tensor& c, const std::vector<Tensor>& p, int64_t rows,
                 int64_t f0, int64_t f1, Tensor q) {
  at::NoGradGuard no_grad;
  const int64_t n_actions = c.size(0), h1 = c.size(1);
  const int64_t af = std::min(n_actions, std::max<int64_t>(1, rows));
  const int64_t bf = std::max<int64_t>(1, rows / af);
  const int64_t block = std::max<int64_t>(1, std::min(bf, f1 - f0)) * af;
  const auto opts = a.options();
  Workspace ws = workspace(opts, h1, p, block, false);
  Tensor q_tile = at::empty({block}, opts);
  const float* a_ptr = a.data_ptr<float>();
  const float* c_ptr = c.data_ptr<float>();
  float* q_ptr = q.data_ptr<float>();
  float* qt = q_tile.data_ptr<float>();
  for (int64_t b0 = f0; b0 < f1; b0 += bf) {
    const int64_t nf = std::min(bf, f1 - b0);
    for (int64_t j0 = 0; j0 < n_actions; j0 += af) {
      const int64_t na = std::min(af, n_actions - j0);
      forward_tile(ws, a_ptr, c_ptr, h1, p, b0, nf, j0, na, qt);
      for (int64_t f = 0; f < nf; ++f)
        std::copy(qt + f * na, qt + (f + 1) * na, q_ptr + (b0 + f) * n_actions + j0);
    }
  }
}

// share(i, f0, f1) over ``k`` contiguous shares of ``n_frames`` frames, each on a thread of
// its own with one intra-op thread (the first on the calling thread); the first error any
// share raised is rethrown once all have finished.
template <typename Share>
void in_shares(int64_t n_frames, int64_t k, const Share& share) {
  std::vector<int64_t> bounds;
  for (int64_t i = 0; i <= k; ++i) bounds.push_back(i * n_frames / k);
  if (k == 1) {
    share(0, bounds[0], bounds[1]);
    return;
  }
  const int threads = at::get_num_threads();
  std::vector<std::exception_ptr> errors(k);
  std::vector<std::thread> pool;
  auto alone = [&](int64_t i) {
    try {
      at::set_num_threads(1);  // this thread's own OpenMP team and MKL setting
      share(i, bounds[i], bounds[i + 1]);
    } catch (...) {
      errors[i] = std::current_exception();
    }
  };
  for (int64_t i = 1; i < k; ++i) pool.emplace_back(alone, i);
  alone(0);
  for (auto& t : pool) t.join();
  at::set_num_threads(threads);
  for (auto& err : errors)
    if (err) std::rethrow_exception(err);
}

}  // namespace

// The whole of _online_tanh_nll's loop over ``workers`` shares of the frames. Returns the
// loss, the sums of Q and Q^2, ga [B, H1], (dL/d(w1 gt^T))^T with its spare ones row
// [m + 1, H1], g_beta and the later layers' gradients, the shares' sums in share order.
std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, std::vector<Tensor>> online_nll(
    const Tensor& a, const Tensor& u1t, const Tensor& c, const Tensor& w1u, const Tensor& actions,
    const Tensor& beta, const c10::optional<Tensor>& log_pi0, const std::vector<Tensor>& params,
    int64_t rows, bool need_grad, int64_t workers) {
  TORCH_CHECK(a.device().is_cpu() && a.scalar_type() == at::kFloat, "float32 CPU tensors only");
  Inputs in;
  in.a = a.contiguous();
  in.u1t = u1t.contiguous();
  in.c = c.contiguous();
  in.w1u = w1u.contiguous();
  in.actions = actions.to(at::kLong).contiguous();
  // The loops index Q by the taken actions: an index out of [0, A) must not reach them.
  TORCH_CHECK(in.actions.numel() == a.size(0), "actions: expected one per frame (", a.size(0),
              "), got ", in.actions.numel());
  if (in.actions.numel() > 0) {
    const int64_t lo = in.actions.min().item<int64_t>(), hi = in.actions.max().item<int64_t>();
    TORCH_CHECK(lo >= 0 && hi < c.size(0), "actions: indices must lie in [0, A=", c.size(0),
                "), got range [", lo, ", ", hi, "]");
  }
  in.beta_t = beta;
  if (log_pi0.has_value()) in.log_pi0 = log_pi0->to(at::kFloat).contiguous();
  for (const auto& t : params) in.params.push_back(t.detach().contiguous());
  in.rows = rows;
  in.need_grad = need_grad;
  const int64_t n_frames = a.size(0);
  const int64_t k = std::max<int64_t>(1, std::min(workers, n_frames));
  Tensor ga = at::zeros_like(in.a);
  std::vector<ShareOut> outs(k);
  // Whole frames per tile where a frame's actions fit one; else the online softmax.
  const bool kept = in.c.size(0) <= std::max<int64_t>(1, rows);
  in_shares(n_frames, k, [&](int64_t i, int64_t f0, int64_t f1) {
    Tensor ga_i = ga.narrow(0, f0, f1 - f0);
    if (kept)
      run_share_kept(in, f0, f1, ga_i, outs[i]);
    else
      run_share(in, f0, f1, ga_i, outs[i]);
  });
  double loss = 0.0, q_sum = 0.0, q2_sum = 0.0, g_beta = 0.0;
  Tensor gw1 = outs[0].gw1;
  std::vector<Tensor> gp = outs[0].gp;
  for (int64_t i = 0; i < k; ++i) {
    loss += outs[i].loss;
    q_sum += outs[i].q_sum;
    q2_sum += outs[i].q2_sum;
    g_beta += outs[i].g_beta;
    if (i > 0) {
      gw1 = gw1 + outs[i].gw1;
      for (size_t j = 0; j < gp.size(); ++j) gp[j] = gp[j] + outs[i].gp[j];
    }
  }
  const auto f32 = a.options();
  return {at::scalar_tensor(loss, f32), at::scalar_tensor(q_sum, f32),
          at::scalar_tensor(q2_sum, f32.dtype(at::kDouble)), ga, gw1,
          at::scalar_tensor(g_beta, beta.options()), gp};
}

// Q [B, A] of a tanh network on the factored path, q[f, j] = rest(tanh(a[f] + c[j])), in
// ``workers`` shares of the frames, each in tiles of at most ``rows`` pairs (no gradient).
Tensor forward_q(const Tensor& a, const Tensor& c, const std::vector<Tensor>& params,
                 int64_t rows, int64_t workers) {
  TORCH_CHECK(a.device().is_cpu() && a.scalar_type() == at::kFloat, "float32 CPU tensors only");
  const Tensor a_c = a.contiguous(), c_c = c.contiguous();
  std::vector<Tensor> p;
  for (const auto& t : params) p.push_back(t.detach().contiguous());
  const int64_t n_frames = a.size(0);
  Tensor q = at::empty({n_frames, c.size(0)}, a.options());
  if (n_frames == 0) return q;
  const int64_t k = std::max<int64_t>(1, std::min(workers, n_frames));
  in_shares(n_frames, k, [&](int64_t, int64_t f0, int64_t f1) {
    run_share_q(a_c, c_c, p, rows, f0, f1, q);
  });
  return q;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("online_nll", &online_nll, "eq. 11 of a tanh network, online over action tiles",
        py::call_guard<py::gil_scoped_release>());
  m.def("forward_q", &forward_q, "Q of a tanh network on the factored path, no gradient",
        py::call_guard<py::gil_scoped_release>());
}

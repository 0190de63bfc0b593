// The particle filter's hot loops (eq. 1-2, the manifold projection, systematic resampling and
// roughening), one pass over the particles each, for CPU. Built and loaded by fused_filter.py.
//
// Each function performs, per element, the same IEEE operations in the same order as its torch
// counterpart in particle_belief.py, geometry.py and resampling.py (built without FMA contraction
// or fast-math), so its outputs equal theirs bit for bit on finite inputs; the tests check it.
// Eager torch pays a dispatch and a pass through memory for each of ~140 ops over [B, N]; here the
// intermediates of a particle stay in registers. Transcendental ops (log-sigmoid) stay in torch.
//
// Layouts: particle states are columns-first, [6, B, N] contiguous (particle_belief.columns_first);
// grippers [B, 4] = (g_x, g_y, cos theta, sin theta); contacts [B] int64 in {-1, 0, 1, 2}.

#include <cmath>
#include <cstdint>
#include <limits>
#include <algorithm>
#include <vector>

namespace {

template <typename T>
inline T max0(T x) {  // torch.clamp_min(x, 0): NaN stays NaN
  return x < T(0) ? T(0) : x;
}

template <typename T>
inline T minimum(T a, T b) {
  return b < a ? b : a;
}

template <typename T>
inline T clamp01(T x) {
  T lo = x < T(0) ? T(0) : x;
  return lo > T(1) ? T(1) : lo;
}

// torch's float sqrt on CPU is MKL's vector sqrt where torch has MKL (not correctly rounded, so
// std::sqrt would differ in the last bit): the loader passes that function, or null for std::sqrt.
// It runs over blocks of a row's particles, so every pass below is a loop over one block.
template <typename T>
using VectorSqrt = void (*)(int n, const T* in, T* out, int64_t mode);
constexpr int64_t kMklMode = 0x2 | 0x100 | 0x140000;  // VML_HA | VML_ERRMODE_IGNORE | VML_FTZDAZ_OFF, as torch
constexpr int64_t kBlock = 256;

template <typename T>
inline void sqrt_block(VectorSqrt<T> vsqrt, T* values, int64_t n) {
  if (vsqrt != nullptr) {
    vsqrt(int(n), values, values, kMklMode);
  } else {
    for (int64_t i = 0; i < n; ++i) values[i] = std::sqrt(values[i]);
  }
}

// Whether every one of `count` indices lies in [0, n): the kernels that gather or scatter by index check
// first, and refuse (return 1) rather than touch memory outside their tensors.
inline bool in_range(const int64_t* index, int64_t count, int64_t n) {
  int64_t low = 0, high = 0;
  for (int64_t i = 0; i < count; ++i) low = std::min(low, index[i]), high = std::max(high, index[i]);
  return low >= 0 && (count == 0 || high < n);
}

// geometry.axis_direction: (cos phi, sin phi) of the unit pairs (cos 2phi, sin 2phi) of n particles
template <typename T>
inline void axis_direction(VectorSqrt<T> vsqrt, const T* cos2, const T* sin2, int64_t n, T* c, T* s) {
  for (int64_t i = 0; i < n; ++i) {
    c[i] = max0((T(1) + cos2[i]) * T(0.5));
    s[i] = max0((T(1) - cos2[i]) * T(0.5));
  }
  sqrt_block(vsqrt, c, n);
  sqrt_block(vsqrt, s, n);
  for (int64_t i = 0; i < n; ++i) s[i] = std::copysign(s[i], sin2[i]);
}

// the squared axis distances to (left, palm, right), as geometry.capsule_gripper_sq_distances
template <typename T>
inline void gripper_sq_distances(const T* s, int64_t stride, T cphi, T sphi, const T* g, T w, T length, T& left,
                                 T& palm, T& right) {
  const T ct = g[2], st = g[3];
  const T dx = s[0] - g[0], dy = s[stride] - g[1];
  const T cx = ct * dx + st * dy, cy = dy * ct - dx * st;
  const T ux = ct * cphi + st * sphi, uy = sphi * ct - cphi * st;
  const T half = max0(s[2 * stride]) * T(0.5);
  const T hx = half * ux, hy = half * uy;
  const T a0x = cx - hx, a0y = cy - hy, a1x = hx + cx, a1y = hy + cy;
  const T a0u = (cx * ux + cy * uy) - half;
  const T cn = cy * ux - cx * uy;
  const T length_2 = half * T(2);
  const T wu = w * uy, wn = w * ux;
  const T lu = ux * length, ln = uy * (-length);
  const T e_pl = wn - cn, e_pr = (-wn) - cn, e_fl = (ln + wn) - cn, e_fr = (ln - wn) - cn;

  auto corner_sq = [&](T along, T across) {
    const T t = along - a0u;
    const T d = t - minimum(max0(t), length_2);
    return d * d + across * across;
  };
  auto finger_end_sq = [&](T px, T py, T offset) {  // offset: -w (left) or +w (right)
    const T clamped = px < T(0) ? T(0) : (px > length ? length : px);
    const T across = py + offset, along = px - clamped;
    return across * across + along * along;
  };
  auto palm_end_sq = [&](T px, T py) {
    const T out = max0(std::abs(py) - w);
    return out * out + px * px;
  };
  auto apart = [](T p, T q) { return (p < q ? q : p) < T(0) ? T(0) : T(1); };

  const T c_pl = corner_sq(wu, e_pl), c_pr = corner_sq(-wu, e_pr);
  const T c_fl = corner_sq(lu + wu, e_fl), c_fr = corner_sq(lu - wu, e_fr);
  left = minimum(minimum(finger_end_sq(a0x, a0y, -w), finger_end_sq(a1x, a1y, -w)), minimum(c_fl, c_pl)) *
         apart(e_pl * e_fl, (a0y - w) * (a1y - w));
  right = minimum(minimum(finger_end_sq(a0x, a0y, w), finger_end_sq(a1x, a1y, w)), minimum(c_fr, c_pr)) *
          apart(e_pr * e_fr, (a0y + w) * (a1y + w));
  palm = minimum(minimum(palm_end_sq(a0x, a0y), palm_end_sq(a1x, a1y)), minimum(c_pl, c_pr)) *
         apart(e_pl * e_pr, a0x * a1x);
}

// Below this x, log-sigmoid(x) = min(x, 0) - log1p(exp(-|x|)) rounds to x: exp(x) is under half an ulp of x.
// torch's log-sigmoid takes ~10x longer on such x (exp underflows to subnormals), and most particles are there.
template <typename T>
constexpr T kLogSigmoidIsX = sizeof(T) == 4 ? T(-20) : T(-40);

// The likelihood before the log-sigmoid: its argument a = x = (r - d_min) / sigma_c (with `surface`, a = -|x| on
// contact rows), a_safe = a where the log-sigmoid needs computing (0 where it is a itself), and the mismatch
// sign(d_z^2 - d_min^2)
template <typename T>
void contact_terms(VectorSqrt<T> vsqrt, const T* states, const T* gripper, const int64_t* contact, int64_t B,
                   int64_t N, T w, T length, T sigma_c, int64_t surface, T* x_out, T* x_safe_out, T* mismatch_out) {
  const int64_t stride = B * N;
  T cphi[kBlock], sphi[kBlock], d_min[kBlock];
  for (int64_t b = 0; b < B; ++b) {
    const T* g = gripper + 4 * b;
    const int64_t z = contact[b];
    const T is0 = z == 0, is1 = z == 1, is2 = z == 2;
    const bool two_sided = surface && z >= 0;
    for (int64_t start = 0; start < N; start += kBlock) {
      const int64_t n = std::min(kBlock, N - start);
      const T* s = states + b * N + start;
      T* x = x_out + b * N + start;
      T* x_safe = x_safe_out + b * N + start;
      T* mismatch = mismatch_out + b * N + start;
      axis_direction(vsqrt, s + 3 * stride, s + 4 * stride, n, cphi, sphi);
      for (int64_t i = 0; i < n; ++i) {
        T left, palm, right;
        gripper_sq_distances(s + i, stride, cphi[i], sphi[i], g, w, length, left, palm, right);
        const T sq_min = minimum(minimum(left, palm), right);
        d_min[i] = sq_min;
        const T diff = ((left * is0 + palm * is1) + right * is2) - sq_min;
        mismatch[i] = diff > T(0) ? T(1) : (diff < T(0) ? T(-1) : T(0));
      }
      sqrt_block(vsqrt, d_min, n);
      for (int64_t i = 0; i < n; ++i) {
        const T gap = (s[5 * stride + i] - d_min[i]) / sigma_c;
        x[i] = two_sided ? -std::abs(gap) : gap;
        x_safe[i] = x[i] > kLogSigmoidIsX<T> ? x[i] : T(0);
      }
    }
  }
}

// log 2 rounded to T from the double, as torch rounds the Python scalar math.log(2) it adds to a T tensor
template <typename T>
constexpr T kLn2 = T(0.693147180559945309417232121458176568);

// The likelihood from the log-sigmoid on: log_alpha (in place, log-sigmoid(a_safe)) - a (1 - touching)
// + (log_mismatch [+ log 2 with `surface`]) touching
template <typename T>
void contact_combine(T* log_alpha, const T* x, const T* mismatch, const int64_t* contact, int64_t B, int64_t N,
                     T log_epsilon, int64_t epsilon_zero, int64_t surface) {
  const T log2 = std::log1p(T(1));  // only ever multiplied by touching = 0
  for (int64_t b = 0; b < B; ++b) {
    const T touching = contact[b] >= 0, not_touching = T(1) - touching;
    T* la = log_alpha + b * N;
    const T* xb = x + b * N;
    const T* mb = mismatch + b * N;
    for (int64_t i = 0; i < N; ++i) {
      const T m = mb[i];
      const T mismatch_term = epsilon_zero ? (m > T(0) ? -INFINITY : (m < T(0) ? log2 : T(-0.0))) : m * log_epsilon;
      const T log_mismatch = surface ? mismatch_term + kLn2<T> : mismatch_term;
      const T log_sigmoid = xb[i] > kLogSigmoidIsX<T> ? la[i] : xb[i];
      la[i] = (log_sigmoid - xb[i] * not_touching) + log_mismatch * touching;
    }
  }
}

// geometry.closest_points_segments up to its sqrt: the closest points' gap (cp - cq) and its squared norm
template <typename T>
inline T closest_gap_sq(T p0x, T p0y, T p1x, T p1y, T q0x, T q0y, T q1x, T q1y, T& gx, T& gy) {
  const T eps = T(1e-9);
  const T d1x = p1x - p0x, d1y = p1y - p0y, d2x = q1x - q0x, d2y = q1y - q0y, rx = p0x - q0x, ry = p0y - q0y;
  const T a = d1x * d1x + d1y * d1y, e = d2x * d2x + d2y * d2y;
  const T f = d2x * rx + d2y * ry, c = d1x * rx + d1y * ry, b = d1x * d2x + d1y * d2y;
  const T a_safe = a < eps ? eps : a, e_safe = e < eps ? eps : e;
  const T denom = a * e - b * b;
  // every candidate is computed and then selected, as torch.where does (and so the loop vectorizes)
  const T s_line = clamp01((b * f - c * e) / (denom < eps ? eps : denom));
  const T s_start = clamp01(-c / a_safe), s_end = clamp01((b - c) / a_safe), t_point = clamp01(f / e_safe);
  T s = denom > eps ? s_line : T(0);
  T t = (b * s + f) / e_safe;
  s = t < T(0) ? s_start : (t > T(1) ? s_end : s);
  t = clamp01(t);
  const bool p_is_point = a <= eps, q_is_point = e <= eps;
  s = p_is_point ? T(0) : (q_is_point ? s_start : s);
  t = q_is_point ? T(0) : (p_is_point ? t_point : t);
  gx = (p0x + d1x * s) - (q0x + d2x * t), gy = (p0y + d1y * s) - (q0y + d2y * t);
  return gx * gx + gy * gy;
}

// geometry.capsule_touching_segment on the particles states[:, b, ancestors[b]] and row b's segment [2, 2];
// normal [B, 2] is each segment's unit normal before the side flip; out is columns-first [6, B, M].
template <typename T>
int touching_segment(VectorSqrt<T> vsqrt, const T* states, int64_t B, int64_t N, const int64_t* ancestors,
                     int64_t M, const T* segment, const T* normal, T* out) {
  if (!in_range(ancestors, B * M, N)) return 1;
  const int64_t stride = B * N, out_stride = B * M;
  // one array per quantity: gcc vectorizes these loops over plain arrays, not over rows of a 2D one
  T cx[kBlock], cy[kBlock], d[kBlock], c2[kBlock], s2[kBlock], r[kBlock], cphi[kBlock], sphi[kBlock];
  T a0x[kBlock], a0y[kBlock], a1x[kBlock], a1y[kBlock], snx[kBlock], sny[kBlock], dist[kBlock];
  T gap_x[kBlock], gap_y[kBlock];
  T* columns[6] = {cx, cy, d, c2, s2, r};
  for (int64_t b = 0; b < B; ++b) {
    const T q0x = segment[4 * b], q0y = segment[4 * b + 1], q1x = segment[4 * b + 2], q1y = segment[4 * b + 3];
    const T nx = normal[2 * b], ny = normal[2 * b + 1];
    for (int64_t start = 0; start < M; start += kBlock) {
      const int64_t n = std::min(kBlock, M - start);
      const int64_t* idx = ancestors + b * M + start;
      for (int c = 0; c < 6; ++c)
        for (int64_t i = 0; i < n; ++i) columns[c][i] = states[c * stride + b * N + idx[i]];
      axis_direction(vsqrt, c2, s2, n, cphi, sphi);
      for (int64_t i = 0; i < n; ++i) {  // the axis ends and their distance to the segment
        const T side = ((cx[i] - q0x) * nx + (cy[i] - q0y) * ny) < T(0) ? T(-1) : T(1);
        snx[i] = nx * side, sny[i] = ny * side;
        const T h = T(0.5) * max0(d[i]);
        const T ox = cphi[i] * h, oy = sphi[i] * h;
        a0x[i] = cx[i] - ox, a0y[i] = cy[i] - oy, a1x[i] = cx[i] + ox, a1y[i] = cy[i] + oy;
        dist[i] = closest_gap_sq(a0x[i], a0y[i], a1x[i], a1y[i], q0x, q0y, q1x, q1y, gap_x[i], gap_y[i]);
      }
      sqrt_block(vsqrt, dist, n);
      for (int64_t i = 0; i < n; ++i) {  // an axis crossing the segment is pushed out first
        const T depth = minimum((a0x[i] - q0x) * snx[i] + (a0y[i] - q0y) * sny[i],
                                (a1x[i] - q0x) * snx[i] + (a1y[i] - q0y) * sny[i]);
        const T push = dist[i] <= T(1e-6) ? r[i] - depth : T(0);
        const T px = push * snx[i], py = push * sny[i];
        cx[i] = cx[i] + px, cy[i] = cy[i] + py;
        const T p0x = a0x[i] + px, p0y = a0y[i] + py, p1x = a1x[i] + px, p1y = a1y[i] + py;
        dist[i] = closest_gap_sq(p0x, p0y, p1x, p1y, q0x, q0y, q1x, q1y, gap_x[i], gap_y[i]);
      }
      sqrt_block(vsqrt, dist, n);
      for (int64_t i = 0; i < n; ++i) {  // then moved along the closest points' normal to distance r
        const T safe = dist[i] < T(1e-9) ? T(1e-9) : dist[i];
        const T step = dist[i] > T(1e-9) ? r[i] - dist[i] : T(0);
        cx[i] = cx[i] + step * (gap_x[i] / safe);
        cy[i] = cy[i] + step * (gap_y[i] / safe);
      }
      for (int c = 0; c < 6; ++c)
        for (int64_t i = 0; i < n; ++i) out[c * out_stride + b * M + start + i] = columns[c][i];
    }
  }
  return 0;
}

// resampling.systematic_draw for rows of weights [R, N] (float32 cumsum accumulates in double, as torch's).
// index_j = #{i : b_i <= j}. For weights >= 0 the b_i ascend, and index_j is the running maximum of
// last[b] = 1 + the last i with b_i = b: stores only, no chain of increments on one counter. Rows whose
// b_i do not ascend (negative weights) take torch's histogram. Gives the number of rows whose weights do
// not sum to a positive finite number (torch fails on them with an out-of-range index; they are skipped).
template <typename T>
int systematic_draw(const T* weights, int64_t R, int64_t N, int64_t num, const T* offset, int64_t* out) {
  int invalid = 0;
  std::vector<T> cdf(N), positions(N);
  std::vector<int64_t> bins(N), last(num + 1);
  for (int64_t row = 0; row < R; ++row) {
    double acc = 0.0;
    for (int64_t i = 0; i < N; ++i) cdf[i] = T(acc += weights[row * N + i]);
    const T total = cdf[N - 1];
    if (!(total > T(0) && total <= std::numeric_limits<T>::max())) {
      ++invalid;
      continue;
    }
    const T scale = (T(1) / total) * T(num);
    const T u = offset[row];
    int64_t below_total = 0, descents = 0;
    for (int64_t i = 0; i < N; ++i) {  // in separate loops: the conversion and the counts vectorize
      T below = std::ceil(cdf[i] * scale - u);
      below = below > T(0) ? below : T(0);  // torch's clamp_(0, num) (and a NaN, never an index, to 0)
      positions[i] = below < T(num) ? below : T(num);
    }
    for (int64_t i = 0; i < N; ++i) bins[i] = int64_t(positions[i]);
    for (int64_t i = 0; i < N; ++i) below_total += cdf[i] < total;
    for (int64_t i = 1; i < N; ++i) descents += bins[i] < bins[i - 1];
    std::fill(last.begin(), last.end(), 0);
    if (descents == 0) {
      for (int64_t i = 0; i < N; ++i) last[bins[i]] = i + 1;
    } else {
      for (int64_t i = 0; i < N; ++i) ++last[bins[i]];
      for (int64_t j = 1; j <= num; ++j) last[j] += last[j - 1];
    }
    int64_t* o = out + row * num;
    int64_t index = 0;
    for (int64_t j = 0; j < num; ++j) {
      index = last[j] > index ? last[j] : index;  // with the histogram, last is already its running sum
      o[j] = index < below_total ? index : below_total;
    }
  }
  return invalid;
}

// ParticleFilter._resample_roughened after the draw: out[:, r] = states[:, r, index[r]] + scale[:, r] * noise[r]
// (one rounding: torch's CPU addcmul is a fused multiply-add),
// then d, r >= 0 and the (cos 2phi, sin 2phi) pair back onto the unit circle. noise [R, 6, N], scale [6, R].
template <typename T>
int roughen(const T* states, int64_t R, int64_t N, const int64_t* index, const T* scale, const T* noise, T* out) {
  if (!in_range(index, R * N, N)) return 1;
  const int64_t stride = R * N;
  for (int64_t row = 0; row < R; ++row) {
    const T* s = states + row * N;
    const int64_t* idx = index + row * N;
    const T* eta = noise + row * 6 * N;
    T* o = out + row * N;
    T k[6];
    for (int c = 0; c < 6; ++c) k[c] = scale[c * R + row];
    for (int64_t i = 0; i < N; ++i) {  // the gather, particle by particle (indices ascend: memory is read in order)
      const T* from = s + idx[i];
      for (int c = 0; c < 6; ++c) o[c * stride + i] = std::fma(k[c], eta[c * N + i], from[c * stride]);
    }
    T* d = o + 2 * stride;
    T* cos2 = o + 3 * stride;
    T* sin2 = o + 4 * stride;
    T* r = o + 5 * stride;
    for (int64_t i = 0; i < N; ++i) {  // then contiguous, vectorized: d, r >= 0 and the angle pair normalised
      d[i] = max0(d[i]), r[i] = max0(r[i]);
      T norm_sq = cos2[i] * cos2[i] + sin2[i] * sin2[i];
      norm_sq = norm_sq < T(1e-18) ? T(1e-18) : norm_sq;
      const T inv = T(1) / std::sqrt(norm_sq);  // torch's rsqrt: an exact sqrt, then a division
      cos2[i] = cos2[i] * inv, sin2[i] = sin2[i] * inv;
    }
  }
  return 0;
}

// out[:, b, index[b, j]] = values[:, b, j] for out [6, B, N] and values [6, B, M] (index_copy_ on the flat rows)
template <typename T>
int scatter_columns(T* out, int64_t B, int64_t N, const int64_t* index, int64_t M, const T* values) {
  if (!in_range(index, B * M, N)) return 1;
  for (int64_t c = 0; c < 6; ++c)
    for (int64_t b = 0; b < B; ++b)
      for (int64_t j = 0; j < M; ++j) out[(c * B + b) * N + index[b * M + j]] = values[(c * B + b) * M + j];
  return 0;
}

// torch's CPU sum over a contiguous last dim (ATen's cascade_sum, vectorized_inner_sum): the row is read as
// vectors of L lanes; four interleaved accumulators take every fourth vector, in levels of 2^p vectors
// summed into the next level (multi_row_sum); then the leftover vectors, the four accumulators, the
// scalars after the last whole vector and the L lanes are added up, in that order. value(i) gives element i,
// so a product is summed without being stored (its rounding is that of torch's elementwise op).
template <typename T, int L, typename Value>
T torch_row_sum(Value value, int64_t n) {
  constexpr int64_t ilp = 4, levels = 4;
  const int64_t vectors = n / L, rows = vectors / ilp;
  int64_t log2 = 1;
  if (rows > 2) {
    log2 = 0;
    for (uint64_t x = uint64_t(rows) - 1; x != 0; x >>= 1) ++log2;
  }
  const int64_t power = std::max<int64_t>(4, log2 / levels), step = int64_t(1) << power, mask = step - 1;
  T acc[levels][ilp][L] = {};
  auto add_vector = [&](T* into, int64_t v) {
    for (int l = 0; l < L; ++l) into[l] += value(v * L + l);
  };
  int64_t i = 0;
  while (i + step <= rows) {
    for (int64_t j = 0; j < step; ++j, ++i)
      for (int64_t k = 0; k < ilp; ++k) add_vector(acc[0][k], i * ilp + k);
    for (int64_t j = 1; j < levels; ++j) {
      for (int64_t k = 0; k < ilp; ++k)
        for (int l = 0; l < L; ++l) acc[j][k][l] += acc[j - 1][k][l], acc[j - 1][k][l] = T(0);
      if ((i & (mask << (j * power))) != 0) break;
    }
  }
  for (; i < rows; ++i)
    for (int64_t k = 0; k < ilp; ++k) add_vector(acc[0][k], i * ilp + k);
  for (int64_t j = 1; j < levels; ++j)
    for (int64_t k = 0; k < ilp; ++k)
      for (int l = 0; l < L; ++l) acc[0][k][l] += acc[j][k][l];
  for (int64_t v = rows * ilp; v < vectors; ++v) add_vector(acc[0][0], v);
  for (int64_t k = 1; k < ilp; ++k)
    for (int l = 0; l < L; ++l) acc[0][0][l] += acc[0][k][l];
  T total = T(0);
  for (int64_t e = vectors * L; e < n; ++e) total += value(e);
  for (int l = 0; l < L; ++l) total += acc[0][0][l];
  return total;
}

// torch_row_sum with torch's vector width (rows shorter than one vector take its scalar loop, L = 1)
template <typename T, typename Value>
T torch_sum(Value value, int64_t n, int64_t vector_bytes) {
  const int64_t lanes = vector_bytes / int64_t(sizeof(T));
  if (n < lanes) return torch_row_sum<T, 1>(value, n);
  switch (lanes) {
    case 4: return torch_row_sum<T, 4>(value, n);
    case 8: return torch_row_sum<T, 8>(value, n);
    default: return torch_row_sum<T, 16>(value, n);
  }
}

// torch's x.sum(-1) of x [R, N] (checked against torch at load time)
template <typename T>
void row_sums(int64_t vector_bytes, const T* x, int64_t R, int64_t N, T* out) {
  for (int64_t r = 0; r < R; ++r) out[r] = torch_sum<T>([&](int64_t i) { return x[r * N + i]; }, N, vector_bytes);
}

// particle_belief.weighted_std: per coordinate c and row b, the weighted mean m = sum_i x_i w_i, then
// sqrt(sum_i (x_i - m)^2 w_i); out [6, B]
template <typename T>
void weighted_std(VectorSqrt<T> vsqrt, int64_t vector_bytes, const T* states, const T* weights, int64_t B, int64_t N,
                  T* out) {
  for (int64_t c = 0; c < 6; ++c) {
    for (int64_t b = 0; b < B; ++b) {
      const T* x = states + (c * B + b) * N;
      const T* w = weights + b * N;
      const T mean = torch_sum<T>([&](int64_t i) { return x[i] * w[i]; }, N, vector_bytes);
      auto deviation = [&](int64_t i) {
        const T d = x[i] - mean;
        return (d * d) * w[i];
      };
      out[c * B + b] = torch_sum<T>(deviation, N, vector_bytes);
    }
  }
  sqrt_block(vsqrt, out, 6 * B);
}

}  // namespace

#define BEACON_KERNELS(T, SUFFIX)                                                                                 \
  extern "C" void sqrt_##SUFFIX(VectorSqrt<T> vsqrt, T* values, int64_t n) {                                     \
    for (int64_t start = 0; start < n; start += kBlock) sqrt_block(vsqrt, values + start, std::min(kBlock, n - start)); \
  }                                                                                                               \
  extern "C" void contact_terms_##SUFFIX(VectorSqrt<T> vsqrt, const T* states, const T* gripper, const int64_t* contact, int64_t B,    \
                                         int64_t N, double w, double length, double sigma_c, int64_t surface, T* x, T* x_safe, T* mismatch) {  \
    contact_terms<T>(vsqrt, states, gripper, contact, B, N, T(w), T(length), T(sigma_c), surface, x, x_safe, mismatch);                   \
  }                                                                                                               \
  extern "C" void contact_combine_##SUFFIX(T* log_alpha, const T* x, const T* mismatch, const int64_t* contact,   \
                                           int64_t B, int64_t N, double log_epsilon, int64_t epsilon_zero, int64_t surface) {           \
    contact_combine<T>(log_alpha, x, mismatch, contact, B, N, T(log_epsilon), epsilon_zero, surface);                      \
  }                                                                                                               \
  extern "C" int touching_segment_##SUFFIX(VectorSqrt<T> vsqrt, const T* states, int64_t B, int64_t N, const int64_t* ancestors,       \
                                            int64_t M, const T* segment, const T* normal, T* out) {               \
    return touching_segment<T>(vsqrt, states, B, N, ancestors, M, segment, normal, out);                                        \
  }                                                                                                               \
  extern "C" int scatter_columns_##SUFFIX(T* out, int64_t B, int64_t N, const int64_t* index, int64_t M,          \
                                           const T* values) {                                                      \
    return scatter_columns<T>(out, B, N, index, M, values);                                                              \
  }                                                                                                               \
  extern "C" void row_sums_##SUFFIX(int64_t vector_bytes, const T* x, int64_t R, int64_t N, T* out) {          \
    row_sums<T>(vector_bytes, x, R, N, out);                                                                      \
  }                                                                                                               \
  extern "C" void weighted_std_##SUFFIX(VectorSqrt<T> vsqrt, int64_t vector_bytes, const T* states,              \
                                        const T* weights, int64_t B, int64_t N, T* out) {                         \
    weighted_std<T>(vsqrt, vector_bytes, states, weights, B, N, out);                                       \
  }                                                                                                               \
  extern "C" int systematic_draw_##SUFFIX(const T* weights, int64_t R, int64_t N, int64_t num, const T* offset,  \
                                           int64_t* out) {                                                        \
    return systematic_draw<T>(weights, R, N, num, offset, out);                                                          \
  }                                                                                                               \
  extern "C" int roughen_##SUFFIX(const T* states, int64_t R, int64_t N, const int64_t* index, const T* scale,    \
                                   const T* noise, T* out) {                                                      \
    return roughen<T>(states, R, N, index, scale, noise, out);                                                           \
  }

BEACON_KERNELS(float, f32)
BEACON_KERNELS(double, f64)

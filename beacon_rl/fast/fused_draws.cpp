// The particle filter's per-row random draws (FilterDraws) in one C++ call: torch's own numbers, faster.
// Built and loaded by fused_draws.py as a torch extension.
//
// Each row has its own torch.Generator. For each row this runs torch's CPU code for that draw (the
// templates of ATen/native/cpu/DistributionTemplates.h, compiled here with the AVX2 Box-Muller that
// torch's kernel uses) on a copy of the row's mt19937 engine, and writes the engine back. What is
// faster: the Mersenne twister's words are produced a block at a time (vectorized), not through one
// out-of-line call per number, and the loop over rows runs here, not in Python.
#define CPU_CAPABILITY_AVX2
#include <ATen/CPUGeneratorImpl.h>
#include <ATen/native/cpu/DistributionTemplates.h>
#include <torch/extension.h>

#include <algorithm>
#include <mutex>
#include <vector>

namespace {

constexpr int kN = 624, kM = 397;
constexpr uint32_t kMatrixA = 0x9908b0df, kUpper = 0x80000000, kLower = 0x7fffffff;

// at::mt19937's next_state, in loops the compiler vectorizes
void next_state(at::mt19937_data_pod& d) {
  uint32_t* p = d.state_.data();
  d.left_ = kN;
  d.next_ = 0;
  auto twist = [](uint32_t u, uint32_t v) { return (((u & kUpper) | (v & kLower)) >> 1) ^ ((v & 1) ? kMatrixA : 0u); };
  for (int i = 0; i < kN - kM; ++i) p[i] = p[i + kM] ^ twist(p[i], p[i + 1]);
  for (int i = kN - kM; i < kN - 1; ++i) p[i] = p[i + kM - kN] ^ twist(p[i], p[i + 1]);
  p[kN - 1] = p[kM - 1] ^ twist(p[kN - 1], p[0]);
}

inline uint32_t temper(uint32_t y) {
  y ^= (y >> 11);
  y ^= (y << 7) & 0x9d2c5680;
  y ^= (y << 15) & 0xefc60000;
  return y ^ (y >> 18);
}

// n successive outputs of at::mt19937::operator() into out, the engine state advanced exactly as n calls would
void generate(at::mt19937_data_pod& d, uint32_t* out, int64_t n) {
  int64_t i = 0;
  while (i < n) {
    if (d.left_ == 1) {  // the call that twists: --left_ reaches 0
      next_state(d);
      out[i++] = temper(d.state_[d.next_++]);
      continue;
    }
    const int64_t m = std::min<int64_t>(d.left_ - 1, n - i);
    const uint32_t* s = d.state_.data() + d.next_;
    for (int64_t j = 0; j < m; ++j) out[i + j] = temper(s[j]);
    d.next_ += uint32_t(m), d.left_ -= int(m), i += m;
  }
}

// hands the pre-generated words to torch's distribution templates, in the order they ask for them
struct Words {
  const uint32_t* next;
  std::mutex mutex_;
  uint32_t random() { return *next++; }
  uint64_t random64() { TORCH_CHECK(false, "fused_draws: 64-bit draws are not used"); }
};

// Applies fill(row, words) to each row with its generator; `words(row)` says how many mt19937 outputs the
// fill takes, so the engine moves by exactly that much.
template <typename Count, typename Fill>
void per_row(const std::vector<at::Generator>& generators, int64_t rows, Count words, Fill fill) {
  TORCH_CHECK(int64_t(generators.size()) == rows, "fused_draws: one generator per row");
  std::vector<uint32_t> buffer;
  for (int64_t r = 0; r < rows; ++r) {
    auto* generator = at::check_generator<at::CPUGeneratorImpl>(generators[r]);
    std::lock_guard<std::mutex> lock(generator->mutex_);
    at::mt19937_data_pod state = generator->engine().data();
    buffer.resize(words(r));
    generate(state, buffer.data(), int64_t(buffer.size()));
    Words source{buffer.data()};
    fill(r, &source);
    at::mt19937 engine;
    engine.set_data(state);
    generator->set_engine(engine);
  }
}

// torch's uniform_(0, 1) of a float32 tensor, one element per row (one word each): out [R]
void uniform_rows(const std::vector<at::Generator>& generators, at::Tensor out) {
  float* data = out.data_ptr<float>();
  per_row(
      generators, out.size(0), [](int64_t) { return 1; },
      [&](int64_t r, Words* words) {
        at::uniform_real_distribution<float> uniform(0, 1);
        data[r] = uniform(words);
      });
}

// torch's normal_(0, 1) of each float32 row of out [R, ...] (contiguous rows of >= 16 elements: its
// normal_fill, which draws one word per element and 16 more when the size is not a multiple of 16)
void normal_rows(const std::vector<at::Generator>& generators, at::Tensor out) {
  const int64_t size = out[0].numel();
  TORCH_CHECK(size >= 16 && out.is_contiguous(), "fused_draws: rows of >= 16 contiguous elements");
  auto rows = out.unbind(0);
  per_row(
      generators, out.size(0), [&](int64_t) { return size + (size % 16 != 0 ? 16 : 0); },
      [&](int64_t r, Words* words) { at::native::templates::cpu::normal_fill<float>(rows[r], 0.0, 1.0, words); });
}

// uniform_rows into offsets [R], then normal_rows into noise [R, ...], row by row
void uniform_then_normal_rows(const std::vector<at::Generator>& generators, at::Tensor offsets, at::Tensor noise) {
  const int64_t size = noise[0].numel();
  TORCH_CHECK(size >= 16 && noise.is_contiguous(), "fused_draws: rows of >= 16 contiguous elements");
  float* first = offsets.data_ptr<float>();
  auto rows = noise.unbind(0);
  per_row(
      generators, noise.size(0), [&](int64_t) { return 1 + size + (size % 16 != 0 ? 16 : 0); },
      [&](int64_t r, Words* words) {
        at::uniform_real_distribution<float> uniform(0, 1);
        first[r] = uniform(words);
        at::native::templates::cpu::normal_fill<float>(rows[r], 0.0, 1.0, words);
      });
}

}  // namespace

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("uniform_rows", &uniform_rows);
  m.def("normal_rows", &normal_rows);
  m.def("uniform_then_normal_rows", &uniform_then_normal_rows);
}

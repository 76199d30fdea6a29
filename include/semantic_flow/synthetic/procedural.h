#pragma once
// Deterministic randomness and band-limited procedural patterns for the synthetic scenes.
//
// Everything here is a pure function of its arguments (no global state), so a scene renders the
// same on any thread order, and a surface point keeps its appearance between frames (textures are
// evaluated in the primitive's own coordinates). The pattern functions take a `footprint`: the
// size in the pattern's units of the surface patch one pixel sees. They remove the frequencies
// above the pixel's Nyquist limit (octaves fade out, edges are box-filtered), which is what makes
// the rendered textures free of aliasing without brute-force supersampling.
#include <algorithm>
#include <cmath>
#include <cstdint>

namespace semantic_flow {
namespace synthetic {

// ------------------------------------------------------------------ hashing and random numbers
inline uint64_t mix64(uint64_t x) {  // splitmix64 finaliser
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}
inline uint64_t hashCombine(uint64_t a, uint64_t b) {
  return mix64(a ^ mix64(b));
}

inline uint32_t hash32(int32_t x, int32_t y, int32_t z, uint32_t seed) {
  uint32_t h = seed * 0x9E3779B1u;
  h ^= static_cast<uint32_t>(x) * 0x85EBCA77u;
  h = (h << 13) | (h >> 19);
  h ^= static_cast<uint32_t>(y) * 0xC2B2AE3Du;
  h = (h << 17) | (h >> 15);
  h ^= static_cast<uint32_t>(z) * 0x27D4EB2Fu;
  h ^= h >> 16;
  h *= 0x7FEB352Du;
  h ^= h >> 15;
  h *= 0x846CA68Bu;
  h ^= h >> 16;
  return h;
}
// Uniform in [0, 1).
inline float hashUnit(int32_t x, int32_t y, int32_t z, uint32_t seed) {
  return static_cast<float>(hash32(x, y, z, seed) >> 8) * (1.0f / 16777216.0f);
}

// A small, fast, platform-independent generator (the std:: distributions are not guaranteed to
// give the same numbers on every standard library, and the scenes must be reproducible).
class Rng {
 public:
  explicit Rng(uint64_t seed) : state_(mix64(seed)) {}
  uint64_t next() {
    state_ += 0x9E3779B97F4A7C15ull;
    return mix64(state_);
  }
  double uniform() { return static_cast<double>(next() >> 11) * (1.0 / 9007199254740992.0); }
  double uniform(double a, double b) { return a + (b - a) * uniform(); }
  int integer(int lo, int hi) {  // inclusive
    return lo + static_cast<int>(uniform() * (hi - lo + 1) - 1e-12);
  }
  bool chance(double p) { return uniform() < p; }
  double normal() {
    const double u1 = 1.0 - uniform(), u2 = uniform();
    return std::sqrt(-2.0 * std::log(u1)) * std::cos(6.283185307179586 * u2);
  }
  double sign() { return chance(0.5) ? 1.0 : -1.0; }

 private:
  uint64_t state_;
};

// ------------------------------------------------------------------ noise
inline float smooth5(float t) {
  return t * t * t * (t * (t * 6.f - 15.f) + 10.f);
}
inline float lerpf(float a, float b, float t) {
  return a + (b - a) * t;
}
inline float clamp01(float x) {
  return x < 0.f ? 0.f : (x > 1.f ? 1.f : x);
}
inline float smoothstepf(float e0, float e1, float x) {
  const float t = clamp01((x - e0) / (e1 - e0));
  return t * t * (3.f - 2.f * t);
}

// Value noise in [-1, 1], one lattice cell per unit.
inline float valueNoise2(float x, float y, uint32_t seed) {
  const float fx = std::floor(x), fy = std::floor(y);
  const int32_t ix = static_cast<int32_t>(fx), iy = static_cast<int32_t>(fy);
  const float tx = smooth5(x - fx), ty = smooth5(y - fy);
  const float a = hashUnit(ix, iy, 0, seed), b = hashUnit(ix + 1, iy, 0, seed);
  const float c = hashUnit(ix, iy + 1, 0, seed), d = hashUnit(ix + 1, iy + 1, 0, seed);
  return 2.f * lerpf(lerpf(a, b, tx), lerpf(c, d, tx), ty) - 1.f;
}
inline float valueNoise3(float x, float y, float z, uint32_t seed) {
  const float fx = std::floor(x), fy = std::floor(y), fz = std::floor(z);
  const int32_t ix = static_cast<int32_t>(fx), iy = static_cast<int32_t>(fy),
                iz = static_cast<int32_t>(fz);
  const float tx = smooth5(x - fx), ty = smooth5(y - fy), tz = smooth5(z - fz);
  auto h = [&](int dx, int dy, int dz) { return hashUnit(ix + dx, iy + dy, iz + dz, seed); };
  const float z0 = lerpf(lerpf(h(0, 0, 0), h(1, 0, 0), tx), lerpf(h(0, 1, 0), h(1, 1, 0), tx), ty);
  const float z1 = lerpf(lerpf(h(0, 0, 1), h(1, 0, 1), tx), lerpf(h(0, 1, 1), h(1, 1, 1), tx), ty);
  return 2.f * lerpf(z0, z1, tz) - 1.f;
}

// Weight of a pattern detail of wavelength `lambda` seen through a pixel of size `footprint`:
// 1 well below the Nyquist limit, 0 above it (the detail averages out inside the pixel).
inline float bandWeight(float footprint, float lambda) {
  return 1.f - smoothstepf(0.2f, 0.5f, footprint / lambda);
}

// Fractal sum of `octaves` value-noise octaves, the first of wavelength `lambda`, each next one
// half as long and `gain` times as strong; octaves finer than the footprint are faded out. The
// result is roughly in [-1, 1].
inline float fbm2(float x, float y, float lambda, int octaves, float gain, float footprint,
                  uint32_t seed) {
  float sum = 0.f, amp = 1.f, norm = 0.f, f = 1.f / lambda;
  for (int i = 0; i < octaves; ++i) {
    const float w = bandWeight(footprint, 1.f / f);
    norm += amp;
    if (w <= 0.f) break;
    sum += w * amp * valueNoise2(x * f, y * f, seed + 101u * i);
    amp *= gain;
    f *= 2.03f;
    // Rotate the domain between octaves so the lattice's axes do not show as blocks.
    const float rx = 0.8f * x - 0.6f * y;
    y = 0.6f * x + 0.8f * y;
    x = rx;
  }
  return norm > 0.f ? sum / norm : 0.f;
}
inline float fbm3(float x, float y, float z, float lambda, int octaves, float gain, float footprint,
                  uint32_t seed) {
  float sum = 0.f, amp = 1.f, norm = 0.f, f = 1.f / lambda;
  for (int i = 0; i < octaves; ++i) {
    const float w = bandWeight(footprint, 1.f / f);
    norm += amp;
    if (w <= 0.f) break;
    sum += w * amp * valueNoise3(x * f, y * f, z * f, seed + 101u * i);
    amp *= gain;
    f *= 2.03f;
    // A fixed rotation between octaves (see fbm2).
    const float rx = 0.8f * x - 0.36f * y + 0.48f * z;
    const float ry = 0.6f * x + 0.48f * y - 0.64f * z;
    const float rz = 0.8f * y + 0.6f * z;
    x = rx;
    y = ry;
    z = rz;
  }
  return norm > 0.f ? sum / norm : 0.f;
}

// ------------------------------------------------------------------ box-filtered edges
// Fraction of the interval [x - w/2, x + w/2] inside [a, b] (a box-filtered step pair).
inline float filteredPulse(float a, float b, float x, float w) {
  w = std::max(w, 1e-6f);
  const float lo = std::max(a, x - 0.5f * w), hi = std::min(b, x + 0.5f * w);
  return hi > lo ? (hi - lo) / w : 0.f;
}
// Periodic version: "on" where frac(x) lies in [a, b) (0 <= a < b <= 1, period 1), averaged over
// a window of width w around x.
inline float pulseTrainIntegral(float x, float a, float b) {
  const float fl = std::floor(x);
  const float fr = x - fl;
  return fl * (b - a) + std::min(std::max(fr, a), b) - a;
}
inline float filteredPulseTrain(float a, float b, float x, float w) {
  w = std::max(w, 1e-6f);
  if (w > 1.f) return b - a;  // a whole period inside the pixel: the average
  return (pulseTrainIntegral(x + 0.5f * w, a, b) - pulseTrainIntegral(x - 0.5f * w, a, b)) / w;
}

}  // namespace synthetic
}  // namespace semantic_flow

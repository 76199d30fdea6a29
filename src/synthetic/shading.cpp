#include "semantic_flow/synthetic/shading.h"

#include <algorithm>
#include <cmath>

#include "semantic_flow/synthetic/procedural.h"

namespace semantic_flow {
namespace synthetic {

namespace {

using Vec3 = Eigen::Vector3f;

Vec3 mix(const Vec3& a, const Vec3& b, float t) {
  return a + (b - a) * t;
}

// Surface coordinates of a box face: s runs horizontally along the face, h is the height above
// the frame's ground (local y is down), w is the face's width along s.
struct FaceCoords {
  float s = 0.f, h = 0.f, w = 1.f;
  int axis = 1;  // the normal's axis
};

FaceCoords faceCoords(const SurfaceSample& s) {
  const Primitive& pr = *s.primitive;
  FaceCoords f;
  const Vec3 an = s.n.cwiseAbs();
  f.axis = an.x() > an.y() ? (an.x() > an.z() ? 0 : 2) : (an.y() > an.z() ? 1 : 2);
  if (f.axis == 0) {
    f.s = s.p.z() - pr.lo.z();
    f.w = pr.hi.z() - pr.lo.z();
  } else {
    f.s = s.p.x() - pr.lo.x();
    f.w = pr.hi.x() - pr.lo.x();
  }
  f.h = -s.p.y();
  return f;
}

float tone(uint32_t seed, int a, int b, float amount) {
  return 1.f + amount * (2.f * hashUnit(a, b, 17, seed) - 1.f);
}

// ---------------------------------------------------------------- ground: asphalt and markings
SurfaceLook groundLook(const SurfaceSample& s, const RoadLayout& road) {
  const float x = s.p.x(), z = s.p.z(), fp = s.footprint;
  const uint32_t seed = road.seed;
  bool in_cross = false;
  for (const CrossStreet& c : road.cross_streets)
    if (z >= c.z0 && z <= c.z1) in_cross = true;
  const bool in_road = (x >= road.left && x <= road.right) || in_cross;
  SurfaceLook look;
  if (!in_road) {  // verge: packed earth and weeds
    const float n = fbm2(x, z, 2.f, 7, 0.55f, fp, seed + 5u);
    look.albedo = mix(Vec3(0.12f, 0.1f, 0.07f), Vec3(0.09f, 0.13f, 0.05f), clamp01(0.5f + n));
    return look;
  }
  // Asphalt: large repair patches, medium blotches, fine grain (which fades with distance).
  const float large = fbm2(x, z, 6.f, 2, 0.5f, fp, seed + 11u);
  const float medium = fbm2(x, z, 0.7f, 3, 0.5f, fp, seed + 12u);
  const float grain = fbm2(x, z, 0.06f, 3, 0.6f, fp, seed + 13u);
  float a = 1.f + 0.25f * road.wear * large + 0.12f * medium + 0.35f * grain;
  // Darker tyre tracks along the lanes (periodic in x with the lane width).
  a *= 1.f -
       0.08f * road.wear * filteredPulseTrain(0.15f, 0.35f, (x - road.left) / 1.75f, fp / 1.75f);
  // Crack sealant: thin dark meandering lines where a ridged noise crosses zero.
  const float crack = std::abs(fbm2(x + 31.f, z, 4.f, 3, 0.5f, fp, seed + 14u));
  a *= 1.f - 0.45f * road.wear * (1.f - smoothstepf(0.f, 0.015f + fp * 0.5f, crack)) *
                 bandWeight(fp, 0.05f);
  look.albedo = road.asphalt * std::max(a, 0.2f);

  // Markings (white paint, a little worn).
  const float lw = road.line_width;
  float paint = 0.f;
  if (x >= road.left && x <= road.right) {
    const float dash = filteredPulseTrain(0.f, road.dash_length / road.dash_period,
                                          z / road.dash_period, fp / road.dash_period);
    for (float lx : road.dashed_lines)
      paint = std::max(paint, dash * filteredPulse(lx - 0.5f * lw, lx + 0.5f * lw, x, fp));
    for (float lx : road.solid_lines)
      paint = std::max(paint, filteredPulse(lx - 0.5f * lw, lx + 0.5f * lw, x, fp));
  }
  for (const CrossStreet& c : road.cross_streets) {
    if (!c.crosswalk || x < road.left || x > road.right) continue;
    // Zebra crossing before the junction (stripes along z, 0.5 m wide every 1 m) and stop line.
    const float zebra = filteredPulse(c.z0 - 4.5f, c.z0 - 1.5f, z, fp) *
                        filteredPulseTrain(0.f, 0.5f, x - road.left, fp);
    paint = std::max(paint, zebra);
    const float stop = filteredPulse(c.z0 - 6.f, c.z0 - 5.5f, z, fp) *
                       filteredPulse(0.5f * (road.left + road.right), road.right, x, fp);
    paint = std::max(paint, stop);
  }
  if (paint > 0.f) {
    const float worn = 0.8f + 0.2f * fbm2(x, z, 0.4f, 3, 0.5f, fp, seed + 15u);
    look.albedo = mix(look.albedo, Vec3(0.62f, 0.62f, 0.6f), paint * clamp01(worn));
  }
  return look;
}

// ---------------------------------------------------------------- building walls
Vec3 wallAlbedo(const Material& m, const FaceCoords& f, const SurfaceSample& s,
                const PhotoTextureSet* photos, float* reflect) {
  const float fp = s.footprint;
  const float stain = fbm2(f.s, f.h * 0.3f, 3.f, 3, 0.5f, fp, m.seed + 1u);
  const float grime =
      1.f + m.noise * (0.6f * stain + 0.4f * fbm2(f.s, f.h, 0.25f, 3, 0.5f, fp, m.seed + 2u));
  switch (m.pattern) {
    case WallPattern::kPlain:
      return m.color * grime;
    case WallPattern::kBrick: {
      const float L = m.scale, H = m.scale * 0.3f;
      const float row = std::floor(f.h / H);
      const float u = f.s / L + 0.5f * (static_cast<int>(row) & 1), v = f.h / H;
      const float brick =
          filteredPulseTrain(0.05f, 1.f, u, fp / L) * filteredPulseTrain(0.14f, 1.f, v, fp / H);
      const float t = tone(m.seed, static_cast<int>(std::floor(u)), static_cast<int>(row),
                           0.18f * bandWeight(fp, L));
      return mix(m.color2, m.color * t, brick) * grime;
    }
    case WallPattern::kPanels: {
      const float L = m.scale, H = m.scale * 0.55f;
      const float panel = filteredPulseTrain(0.015f, 1.f, f.s / L, fp / L) *
                          filteredPulseTrain(0.02f, 1.f, f.h / H, fp / H);
      const float t = tone(m.seed, static_cast<int>(std::floor(f.s / L)),
                           static_cast<int>(std::floor(f.h / H)), 0.06f * bandWeight(fp, L));
      return mix(m.color2, m.color * t, panel) * grime;
    }
    case WallPattern::kStone: {
      const float L = m.scale, H = m.scale * 0.5f;
      const float row = std::floor(f.h / H);
      const float u = f.s / L + 0.37f * row;
      const float block = filteredPulseTrain(0.02f, 1.f, u, fp / L) *
                          filteredPulseTrain(0.04f, 1.f, f.h / H, fp / H);
      const float t = tone(m.seed, static_cast<int>(std::floor(u)), static_cast<int>(row),
                           0.12f * bandWeight(fp, L));
      const float grain = 1.f + 0.15f * fbm2(f.s, f.h, 0.05f, 3, 0.6f, fp, m.seed + 3u);
      return mix(m.color2, m.color * t * grain, block) * grime;
    }
    case WallPattern::kGlass: {
      // Curtain wall: glass panes between mullions.
      const float L = m.scale, H = m.scale * 1.4f;
      const float pane = filteredPulseTrain(0.06f, 1.f, f.s / L, fp / L) *
                         filteredPulseTrain(0.08f, 1.f, f.h / H, fp / H);
      *reflect = 0.55f * pane;
      const float t = tone(m.seed, static_cast<int>(std::floor(f.s / L)),
                           static_cast<int>(std::floor(f.h / H)), 0.3f);
      return mix(m.color2, m.color * 0.25f * t, pane);
    }
    case WallPattern::kPhoto:
      if (photos && m.photo >= 0 && m.photo < photos->size())
        return photos->sample(m.photo, f.s / m.scale, -f.h / m.scale, fp / m.scale) *
               (0.8f * grime);
      return m.color * grime;
  }
  return m.color;
}

SurfaceLook facadeLook(const SurfaceSample& s, const PhotoTextureSet* photos) {
  const Material& m = *s.material;
  const FaceCoords f = faceCoords(s);
  SurfaceLook look;
  if (f.axis == 1) {  // top (or bottom) of a wall: coping / roof
    const float n = fbm2(s.p.x(), s.p.z(), 0.5f, 4, 0.5f, s.footprint, m.seed + 9u);
    look.albedo = m.color2 * (1.f + 0.3f * n);
    return look;
  }
  float wall_reflect = 0.f;
  look.albedo = wallAlbedo(m, f, s, photos, &wall_reflect);
  look.reflectance = wall_reflect;
  look.fresnel = wall_reflect > 0.f ? 0.4f : 0.f;
  if (m.win_dx <= 0.f) return look;
  const float top = -s.primitive->lo.y();
  const int cols = static_cast<int>((f.w - 1.f) / m.win_dx);
  const int rows = static_cast<int>((top - m.win_y0 - 0.8f) / m.win_dy);
  if (cols < 1 || rows < 1) return look;
  const float s0 = 0.5f * (f.w - cols * m.win_dx);
  const float fp = s.footprint;
  const float u = (f.s - s0) / m.win_dx, v = (f.h - m.win_y0) / m.win_dy;
  const float inside = filteredPulse(s0, s0 + cols * m.win_dx, f.s, fp) *
                       filteredPulse(m.win_y0, m.win_y0 + rows * m.win_dy, f.h, fp);
  if (inside <= 0.f) return look;
  const float wa = 0.5f * (1.f - m.win_w / m.win_dx), ha = m.win_h / m.win_dy;
  const float frame_u = 0.08f / m.win_dx, frame_v = 0.08f / m.win_dy;
  const float outer = filteredPulseTrain(std::max(wa - frame_u, 0.f),
                                         std::min(1.f - wa + frame_u, 1.f), u, fp / m.win_dx) *
                      filteredPulseTrain(0.f, std::min(ha + frame_v, 1.f), v, fp / m.win_dy);
  const float glass = filteredPulseTrain(wa, 1.f - wa, u, fp / m.win_dx) *
                      filteredPulseTrain(frame_v, ha, v, fp / m.win_dy);
  const float frame = std::max(outer - glass, 0.f) * inside;
  const float g = glass * inside;
  // Each window has its own interior: dark rooms, curtains, blinds.
  const int ci = static_cast<int>(std::floor(u)), ri = static_cast<int>(std::floor(v));
  const float kind = hashUnit(ci, ri, 3, m.seed);
  Vec3 interior = Vec3(0.025f, 0.027f, 0.03f);
  if (kind > 0.75f)
    interior = Vec3(0.35f, 0.32f, 0.28f) * (0.5f + hashUnit(ci, ri, 4, m.seed));
  else if (kind > 0.6f)  // blinds: horizontal slats
    interior = Vec3(0.3f, 0.3f, 0.3f) *
               (0.4f + 0.6f * filteredPulseTrain(0.f, 0.5f, f.h / 0.05f, fp / 0.05f));
  look.albedo = mix(look.albedo, m.color2, frame);
  look.albedo = mix(look.albedo, interior, g);
  look.reflectance = std::max(look.reflectance, 0.35f * g);
  look.fresnel = std::max(look.fresnel, 0.5f * g);
  return look;
}

// ---------------------------------------------------------------- street
SurfaceLook pavementLook(const SurfaceSample& s) {
  const Material& m = *s.material;
  const float fp = s.footprint;
  SurfaceLook look;
  if (s.n.y() > -0.5f) {  // the sides: plain concrete
    look.albedo = m.color2 * (1.f + 0.2f * fbm2(s.p.z(), s.p.y(), 0.3f, 4, 0.5f, fp, m.seed));
    return look;
  }
  const float x = s.p.x(), z = s.p.z();
  const float paved = filteredPulse(m.band0, m.band1, x, fp);
  Vec3 tiles = m.color;
  if (paved > 0.f) {
    const float L = m.scale;
    const float u = (x - m.band0) / L, v = z / L;
    const float tile =
        filteredPulseTrain(0.04f, 1.f, u, fp / L) * filteredPulseTrain(0.04f, 1.f, v, fp / L);
    const float t = tone(m.seed, static_cast<int>(std::floor(u)), static_cast<int>(std::floor(v)),
                         0.1f * bandWeight(fp, L));
    const float dirt = 1.f + 0.25f * fbm2(x, z, 2.5f, 3, 0.5f, fp, m.seed + 1u) +
                       0.15f * fbm2(x, z, 0.04f, 2, 0.5f, fp, m.seed + 2u);
    tiles = mix(m.color * 0.55f, m.color * t, tile) * dirt;
  }
  const float g = fbm2(x, z, 1.5f, 6, 0.6f, fp, m.seed + 3u);
  const float blades = fbm2(x, z, 0.04f, 3, 0.6f, fp, m.seed + 4u);
  const Vec3 grass = mix(Vec3(0.04f, 0.09f, 0.02f), Vec3(0.1f, 0.14f, 0.05f), clamp01(0.5f + g)) *
                     (1.f + 0.5f * blades);
  look.albedo = mix(grass, tiles, paved);
  return look;
}

SurfaceLook curbLook(const SurfaceSample& s) {
  const Material& m = *s.material;
  const Primitive& pr = *s.primitive;
  const bool along_z = (pr.hi.z() - pr.lo.z()) > (pr.hi.x() - pr.lo.x());
  const float a = along_z ? s.p.z() : s.p.x();
  const float joint =
      1.f - 0.6f * (1.f - filteredPulseTrain(0.02f, 1.f, a / m.scale, s.footprint / m.scale));
  const float n = fbm2(a, s.p.y() + s.p.x(), 0.2f, 4, 0.5f, s.footprint, m.seed);
  const float t = tone(m.seed, static_cast<int>(std::floor(a / m.scale)), 0,
                       0.08f * bandWeight(s.footprint, m.scale));
  SurfaceLook look;
  look.albedo = m.color * (joint * t * (1.f + 0.2f * n) * (s.n.y() < -0.5f ? 1.1f : 1.f));
  return look;
}

SurfaceLook grassLook(const SurfaceSample& s) {
  const Material& m = *s.material;
  const float g = fbm3(s.p.x(), s.p.y(), s.p.z(), 1.2f, 6, 0.6f, s.footprint, m.seed);
  const float blades = fbm2(s.p.x(), s.p.z(), 0.04f, 3, 0.6f, s.footprint, m.seed + 1u);
  SurfaceLook look;
  look.albedo = mix(m.color2, m.color, clamp01(0.5f + 1.2f * g)) * (1.f + 0.5f * blades);
  return look;
}

SurfaceLook barkLook(const SurfaceSample& s) {
  const Material& m = *s.material;
  const Primitive& pr = *s.primitive;
  const Vec3 c = 0.5f * (pr.lo + pr.hi);
  const float r = 0.5f * (pr.hi.x() - pr.lo.x());
  const float arc = std::atan2(s.p.z() - c.z(), s.p.x() - c.x()) * r;
  const float n = fbm2(arc * 6.f, s.p.y() * 0.8f, 0.5f, 4, 0.55f, s.footprint, m.seed);
  SurfaceLook look;
  look.albedo = m.color * (1.f + 0.45f * n);
  return look;
}

SurfaceLook foliageLook(const SurfaceSample& s) {
  const Material& m = *s.material;
  const float fp = s.footprint;
  const Vec3& p = s.p;
  // Leaves (~10 cm), clusters of leaves (~0.5 m) and gaps into the dark inside of the crown.
  const float leaves = fbm3(p.x(), p.y(), p.z(), 0.09f, 4, 0.65f, fp, m.seed);
  const float clusters = fbm3(p.x(), p.y(), p.z(), 0.5f, 3, 0.55f, fp, m.seed + 1u);
  const float gaps = smoothstepf(-0.45f, 0.05f, 0.6f * leaves + 0.8f * clusters);
  const float hue =
      clamp01(0.5f + 1.2f * fbm3(p.x(), p.y(), p.z(), 1.2f, 2, 0.5f, fp, m.seed + 2u));
  const Vec3 leaf = mix(m.color2, m.color, hue) * (1.f + 1.1f * leaves);
  SurfaceLook look;
  look.albedo = mix(m.color2 * 0.2f, leaf, gaps);
  return look;
}

SurfaceLook signLook(const SurfaceSample& s) {
  const Material& m = *s.material;
  const Primitive& pr = *s.primitive;
  const Vec3 ext = pr.hi - pr.lo;
  SurfaceLook look;
  // The face is the one across the thinnest extent; the other faces are the metal back.
  const int thin = ext.x() < ext.z() ? 0 : 2;
  if (std::abs(s.n[thin]) < 0.5f) {
    look.albedo = Vec3(0.3f, 0.3f, 0.3f);
    return look;
  }
  const int across = thin == 0 ? 2 : 0;
  const float a = s.p[across] - pr.lo[across], b = -s.p.y() + pr.hi.y();
  const float w = ext[across], h = ext.y(), fp = s.footprint, e = 0.08f * std::min(w, h);
  const float inner = filteredPulse(e, w - e, a, fp) * filteredPulse(e, h - e, b, fp);
  const float symbol =
      filteredPulse(0.35f * w, 0.65f * w, a, fp) * filteredPulse(0.3f * h, 0.7f * h, b, fp);
  look.albedo = mix(Vec3(0.7f, 0.7f, 0.68f), m.color, inner);
  look.albedo = mix(look.albedo, m.color2, symbol);
  return look;
}

// ---------------------------------------------------------------- vehicles
SurfaceLook carBodyLook(const SurfaceSample& s) {
  const Material& m = *s.material;
  const Primitive& pr = *s.primitive;
  const float fp = s.footprint;
  SurfaceLook look;
  look.albedo =
      m.color * (1.f + m.noise * fbm2(s.p.x() + s.p.y(), s.p.z(), 0.8f, 2, 0.5f, fp, m.seed));
  look.reflectance = 0.05f;
  look.fresnel = 0.25f;
  look.shininess = 60.f;
  const float bottom = -pr.hi.y(), top = -pr.lo.y();
  const float h = -s.p.y() - bottom, H = top - bottom;
  const Vec3 trim(0.03f, 0.03f, 0.035f);
  if (std::abs(s.n.x()) > 0.5f) {  // sides: sill, rubbing strip, door seams
    const float L = pr.hi.z() - pr.lo.z(), z = s.p.z() - pr.lo.z();
    float dark = filteredPulse(-1.f, 0.12f * H, h, fp);
    dark = std::max(dark, 0.5f * filteredPulse(0.45f * H, 0.5f * H, h, fp));
    for (float seam : {0.33f, 0.6f})
      dark = std::max(dark, filteredPulse(seam * L - 0.006f, seam * L + 0.006f, z, fp) *
                                filteredPulse(0.1f * H, H, h, fp));
    look.albedo = mix(look.albedo, trim, dark);
    return look;
  }
  if (std::abs(s.n.z()) > 0.5f) {  // front (+z) / back (-z)
    const bool front = s.n.z() > 0.f;
    const float W = pr.hi.x() - pr.lo.x(), x = s.p.x() - pr.lo.x(), fx = std::abs(x - 0.5f * W);
    const float bumper = filteredPulse(-1.f, 0.3f * H, h, fp);
    look.albedo = mix(look.albedo, trim * 1.5f, bumper);
    const float lamp = filteredPulse(0.5f * W - 0.45f, 0.5f * W - 0.08f, fx, fp) *
                       filteredPulse(0.68f * H, 0.92f * H, h, fp);
    const Vec3 lamp_c = front ? Vec3(0.75f, 0.75f, 0.7f) : Vec3(0.55f, 0.03f, 0.02f);
    look.albedo = mix(look.albedo, lamp_c, lamp);
    if (front) {
      const float grille =
          filteredPulse(0.f, 0.5f * W - 0.55f, fx, fp) * filteredPulse(0.55f * H, 0.85f * H, h, fp);
      look.albedo = mix(look.albedo, trim, grille);
    }
    // Licence plate with dark characters.
    const float plate =
        filteredPulse(0.f, 0.26f, fx, fp) * filteredPulse(0.3f * H, 0.3f * H + 0.11f, h, fp);
    if (plate > 0.f) {
      const float chars = filteredPulseTrain(0.15f, 0.75f, (x - 0.5f * W) / 0.045f, fp / 0.045f) *
                          filteredPulse(0.3f * H + 0.025f, 0.3f * H + 0.085f, h, fp) *
                          filteredPulse(0.f, 0.22f, fx, fp);
      look.albedo = mix(look.albedo, mix(Vec3(0.7f, 0.7f, 0.68f), trim, chars), plate);
    }
    look.reflectance = 0.05f * (1.f - bumper);
  }
  return look;
}

SurfaceLook carCabinLook(const SurfaceSample& s) {
  const Material& m = *s.material;
  const Primitive& pr = *s.primitive;
  const float fp = s.footprint;
  SurfaceLook look;
  look.albedo = m.color;
  look.reflectance = 0.05f;
  look.fresnel = 0.25f;
  look.shininess = 60.f;
  if (s.n.y() < -0.5f) return look;  // roof
  const float bottom = -pr.hi.y(), H = pr.hi.y() - pr.lo.y();
  const float h = -s.p.y() - bottom;
  float glass;
  if (std::abs(s.n.x()) > 0.5f) {
    const float L = pr.hi.z() - pr.lo.z(), z = s.p.z() - pr.lo.z();
    glass = filteredPulse(0.08f * H, 0.9f * H, h, fp) * filteredPulse(0.1f, L - 0.12f, z, fp) *
            (1.f - filteredPulse(0.52f * L - 0.06f, 0.52f * L + 0.06f, z, fp));
  } else {
    const float W = pr.hi.x() - pr.lo.x(), x = s.p.x() - pr.lo.x();
    glass = filteredPulse(0.1f * H, 0.92f * H, h, fp) * filteredPulse(0.08f, W - 0.08f, x, fp);
  }
  look.albedo = mix(look.albedo, m.color2 * 0.05f, glass);
  // Windscreens lean back ~50 deg, side windows ~20 deg.
  look.tilt_up = glass * (std::abs(s.n.x()) > 0.5f ? 0.35f : 1.2f);
  look.reflectance = 0.05f + 0.3f * glass;
  look.fresnel = 0.25f + 0.55f * glass;
  look.shininess = 120.f;
  return look;
}

SurfaceLook tyreLook(const SurfaceSample& s) {
  const Primitive& pr = *s.primitive;
  SurfaceLook look;
  look.albedo = Vec3(0.025f, 0.025f, 0.025f);
  if (std::abs(s.n.x()) < 0.5f) return look;  // tread
  const Vec3 c = 0.5f * (pr.lo + pr.hi);
  const float R = 0.5f * (pr.hi.y() - pr.lo.y());
  const float dy = s.p.y() - c.y(), dz = s.p.z() - c.z();
  const float r = std::sqrt(dy * dy + dz * dz) / R;
  const float fp = s.footprint / R;
  const float rim = filteredPulse(-1.f, 0.62f, r, fp);
  // Spokes: a pattern in the angle, which is fine since wheels here do not spin.
  const float ang = std::atan2(dy, dz) / 6.2831853f * 5.f;
  const float spokes =
      std::max(filteredPulseTrain(0.f, 0.45f, ang, fp * 5.f / std::max(r, 0.05f) / 6.28f),
               filteredPulse(-1.f, 0.2f, r, fp));
  look.albedo =
      mix(look.albedo, mix(Vec3(0.05f, 0.05f, 0.05f), Vec3(0.45f, 0.45f, 0.47f), spokes), rim);
  look.reflectance = 0.1f * rim;
  return look;
}

SurfaceLook billboardLook(const SurfaceSample& s, const PhotoTextureSet* photos) {
  const Material& m = *s.material;
  const FaceCoords f = faceCoords(s);
  SurfaceLook look;
  if (photos && m.photo >= 0 && m.photo < photos->size()) {
    const float h = -s.primitive->lo.y() - f.h;  // from the top edge down
    look.albedo = photos->sample(m.photo, f.s / f.w, h / f.w, s.footprint / f.w);
    return look;
  }
  // A poster: coloured blocks and text-like stripes.
  const float u = f.s / m.scale, v = f.h / m.scale;
  const int ci = static_cast<int>(std::floor(u)), ri = static_cast<int>(std::floor(v));
  Vec3 c(hashUnit(ci, ri, 1, m.seed), hashUnit(ci, ri, 2, m.seed), hashUnit(ci, ri, 3, m.seed));
  c = c.cwiseProduct(c) * 0.7f;
  const float bw = bandWeight(s.footprint, m.scale);
  c = mix(m.color, c, bw);
  const float text = filteredPulseTrain(0.f, 0.6f, f.s / 0.08f, s.footprint / 0.08f) *
                     filteredPulseTrain(0.f, 0.4f, f.h / 0.15f, s.footprint / 0.15f);
  look.albedo = mix(c, m.color2, 0.6f * text * (hashUnit(ci, ri, 4, m.seed) > 0.5f ? 1.f : 0.f));
  return look;
}

}  // namespace

SurfaceLook surfaceLook(const SurfaceSample& s, const Scene& scene, const PhotoTextureSet* photos) {
  if (!s.material) return groundLook(s, scene.road);
  const Material& m = *s.material;
  switch (m.kind) {
    case MaterialKind::kPavement:
      return pavementLook(s);
    case MaterialKind::kCurb:
      return curbLook(s);
    case MaterialKind::kGrass:
      return grassLook(s);
    case MaterialKind::kFacade:
      return facadeLook(s, photos);
    case MaterialKind::kRoof: {
      SurfaceLook look;
      look.albedo =
          m.color * (1.f + 0.3f * fbm2(s.p.x(), s.p.z(), 0.4f, 4, 0.5f, s.footprint, m.seed));
      return look;
    }
    case MaterialKind::kMetal: {
      SurfaceLook look;
      look.albedo = m.color * (1.f + m.noise * fbm2(s.p.x() + s.p.z(), s.p.y(), 0.3f, 3, 0.5f,
                                                    s.footprint, m.seed));
      look.reflectance = 0.08f;
      look.shininess = 30.f;
      return look;
    }
    case MaterialKind::kSign:
      return signLook(s);
    case MaterialKind::kBark:
      return barkLook(s);
    case MaterialKind::kFoliage:
      return foliageLook(s);
    case MaterialKind::kCarBody:
      return carBodyLook(s);
    case MaterialKind::kCarCabin:
      return carCabinLook(s);
    case MaterialKind::kTyre:
      return tyreLook(s);
    case MaterialKind::kBillboard:
      return billboardLook(s, photos);
  }
  return SurfaceLook();
}

Eigen::Vector3f skyRadiance(const Lighting& light, const Eigen::Vector3f& dir) {
  const float up = -dir.y();  // elevation sine
  const float e = std::max(up, 0.f);
  Vec3 c = mix(light.sky_horizon, light.sky_zenith, std::pow(e, 0.45f));
  if (up < 0.f) c *= 1.f + 0.5f * up;  // below the horizon (only seen in reflections)
  if (up > 0.01f && light.clouds > 0.f) {
    // Clouds on a plane far above: a function of the direction only (they are at infinity).
    const float px = dir.x() / (up + 0.08f), pz = dir.z() / (up + 0.08f);
    const float n = fbm2(px, pz, 1.2f, 5, 0.5f, 0.002f, light.seed);
    const float cover = smoothstepf(0.55f - light.clouds, 0.95f - light.clouds, 0.5f + n);
    const float shade = 0.75f + 0.35f * fbm2(px + 3.f, pz, 0.6f, 3, 0.5f, 0.002f, light.seed + 1u);
    c = mix(c, light.sky_horizon * shade * 1.1f, cover * smoothstepf(0.01f, 0.12f, up));
  }
  const float sun = std::max(dir.dot(light.sun_dir), 0.f);
  if (sun > 0.5f) {  // glow and disc; pow(0.5, 8) is already negligible
    const float s2 = sun * sun, s4 = s2 * s2, s8 = s4 * s4;
    c += light.sun * (0.15f * s8 + (sun > 0.99f ? 2.f * std::pow(sun, 800.f) : 0.f));
  }
  return c;
}

Eigen::Vector3f environmentRadiance(const Lighting& light, const Eigen::Vector3f& dir) {
  const float up = -dir.y();
  const float az = std::atan2(dir.x(), dir.z());
  // A skyline around the horizon: buildings a few degrees wide with rows of windows, and trees.
  const uint32_t seed = light.seed + 5u;
  const float a = az * 16.f;  // ~3.6 deg per block
  const int block = static_cast<int>(std::floor(a + 0.5f * hashUnit(0, 0, 0, seed)));
  const float kind = hashUnit(block, 2, 0, seed);
  const float height = 0.03f + 0.4f * std::pow(hashUnit(block, 0, 0, seed), 1.5f);
  if (up < -0.01f) {  // the street below the horizon: asphalt with streaks, darker near
    const float n = valueNoise2(az * 30.f, 1.f / (0.02f - up), light.seed + 6u);
    return Vec3(0.1f, 0.1f, 0.1f) * (1.f + 0.5f * n) * (1.f + 3.f * up);
  }
  if (kind < 0.25f) {  // a tree: dark green, ragged top
    const float top = 0.5f * height + 0.08f * valueNoise2(az * 80.f, 0.f, seed + 9u);
    if (up < top)
      return Vec3(0.05f, 0.08f, 0.03f) * (1.f + 0.6f * valueNoise2(az * 200.f, up * 200.f, seed));
    return skyRadiance(light, dir);
  }
  if (up > height) return skyRadiance(light, dir);
  const float tone = hashUnit(block, 1, 0, seed);
  const Vec3 wall = Vec3(0.25f, 0.24f, 0.22f) + Vec3(0.5f, 0.48f, 0.45f) * tone;
  // Windows: rows in elevation, columns in azimuth; some reflect the sky, some are dark.
  const float row = filteredPulseTrain(0.3f, 0.75f, up * 45.f, 0.05f);
  const float col = filteredPulseTrain(0.2f, 0.7f, a * 8.f, 0.05f);
  const float lit = hashUnit(static_cast<int>(std::floor(a * 8.f)),
                             static_cast<int>(std::floor(up * 45.f)), 1, seed);
  const Vec3 glass = lit > 0.6f ? light.sky_horizon * 0.6f : Vec3(0.04f, 0.045f, 0.05f);
  return mix(wall, glass, row * col);
}

Eigen::Vector3f shadeSurface(const SurfaceLook& look, const SurfaceSample& s, const Lighting& light,
                             float sun_visibility, float sky_visibility) {
  const Vec3 n =
      look.tilt_up > 0.f ? Vec3(s.n_world + Vec3(0.f, -look.tilt_up, 0.f)).normalized() : s.n_world;
  const float up = std::max(-n.y(), -1.f);  // 1 facing the sky, -1 facing the ground
  // Sky light from the upper hemisphere plus light bounced off the road.
  const Vec3 ambient = light.ambient * ((0.6f + 0.4f * up) * sky_visibility) +
                       Vec3(0.06f, 0.06f, 0.055f) * (1.f - up);
  const float ndl = std::max(n.dot(light.sun_dir), 0.f) * sun_visibility;
  Vec3 c = look.albedo.cwiseProduct(ambient + light.sun * ndl);
  if (look.reflectance > 0.f || look.fresnel > 0.f) {
    const Vec3 r = s.view - 2.f * s.view.dot(n) * n;
    const float cosv = std::min(std::abs(s.view.dot(n)), 1.f);
    const float m1 = 1.f - cosv, m2 = m1 * m1;
    const float schlick = m2 * m2 * m1;
    const float k = look.reflectance + look.fresnel * schlick;
    if (k > 0.f) c += k * environmentRadiance(light, r);
    if (look.shininess > 0.f && sun_visibility > 0.f)
      c += light.sun *
           (k * sun_visibility * std::pow(std::max(r.dot(light.sun_dir), 0.f), look.shininess));
  }
  return c;
}

}  // namespace synthetic
}  // namespace semantic_flow

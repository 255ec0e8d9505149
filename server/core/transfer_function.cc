// Transfer-function presets and tabulation.
#include "server/core/transfer_function.h"

#include <algorithm>
#include <cmath>
#include <utility>

namespace gvx {

void TransferFunction::Eval(double v, double rgba[4]) const {
  if (points.empty()) {
    rgba[0] = rgba[1] = rgba[2] = rgba[3] = 0;
    return;
  }
  const TfPoint* a = &points.front();
  const TfPoint* b = &points.back();
  if (v <= a->value) b = a;
  else if (v >= b->value) a = b;
  else {
    for (size_t i = 0; i + 1 < points.size(); ++i) {
      if (v >= points[i].value && v <= points[i + 1].value) {
        a = &points[i];
        b = &points[i + 1];
        break;
      }
    }
  }
  const double w = b->value > a->value ? (v - a->value) / (b->value - a->value) : 0.0;
  rgba[0] = a->r + w * (b->r - a->r);
  rgba[1] = a->g + w * (b->g - a->g);
  rgba[2] = a->b + w * (b->b - a->b);
  rgba[3] = a->a + w * (b->a - a->a);
}

std::vector<std::string> PresetNames() {
  return {"ct-bone", "ct-soft-tissue", "ct-vessels", "ct-lung", "mr-default", "grayscale"};
}

bool GetPreset(const std::string& name, const VolumeInfo& info, TransferFunction* out) {
  TransferFunction tf;
  tf.name = name;
  if (name == "ct-bone") {
    tf.points = {{150, 0.8f, 0.5f, 0.4f, 0.0f},   {250, 0.9f, 0.7f, 0.55f, 0.08f},
                 {500, 0.95f, 0.9f, 0.8f, 0.35f}, {1000, 1.0f, 0.98f, 0.92f, 0.7f},
                 {2000, 1.0f, 1.0f, 1.0f, 0.85f}};
  } else if (name == "ct-soft-tissue") {
    tf.points = {{-600, 0.0f, 0.0f, 0.0f, 0.0f},  {-400, 0.75f, 0.55f, 0.45f, 0.004f},
                 {-100, 0.85f, 0.6f, 0.45f, 0.01f}, {20, 0.8f, 0.35f, 0.3f, 0.03f},
                 {80, 0.9f, 0.45f, 0.35f, 0.08f},   {200, 0.95f, 0.8f, 0.7f, 0.2f},
                 {700, 1.0f, 0.97f, 0.9f, 0.6f}};
  } else if (name == "ct-vessels") {
    tf.points = {{120, 0.6f, 0.1f, 0.1f, 0.0f},  {180, 0.85f, 0.2f, 0.15f, 0.15f},
                 {350, 1.0f, 0.45f, 0.35f, 0.5f}, {600, 1.0f, 0.9f, 0.85f, 0.3f},
                 {1200, 1.0f, 1.0f, 1.0f, 0.6f}};
  } else if (name == "ct-lung") {
    tf.points = {{-1000, 0.0f, 0.0f, 0.0f, 0.0f}, {-920, 0.0f, 0.0f, 0.0f, 0.0f},
                 {-850, 0.55f, 0.65f, 0.85f, 0.01f}, {-600, 0.75f, 0.8f, 0.95f, 0.04f},
                 {-400, 0.0f, 0.0f, 0.0f, 0.0f}, {150, 0.0f, 0.0f, 0.0f, 0.0f},
                 {250, 1.0f, 0.4f, 0.35f, 0.3f}};
  } else if (name == "mr-default" || name == "grayscale") {
    // A ramp over the default window (or the value range), in modality units.
    double lo, hi;
    if (info.has_window && info.window_width > 0) {
      lo = (info.window_center - info.window_width / 2) * info.rescale_slope + info.rescale_intercept;
      hi = (info.window_center + info.window_width / 2) * info.rescale_slope + info.rescale_intercept;
    } else {
      lo = info.value_min * info.rescale_slope + info.rescale_intercept;
      hi = info.value_max * info.rescale_slope + info.rescale_intercept;
    }
    // A negative rescale slope maps the stored window's top to the modality bottom.
    if (lo > hi) std::swap(lo, hi);
    if (!(hi > lo)) hi = lo + 1;
    const double q = lo + 0.15 * (hi - lo);
    tf.points = {{q, 0.0f, 0.0f, 0.0f, 0.0f}, {hi, 1.0f, 1.0f, 1.0f, 0.25f}};
    if (name == "mr-default") tf.points = {{q, 0.9f, 0.75f, 0.6f, 0.0f}, {hi, 1.0f, 0.95f, 0.9f, 0.3f}};
  } else {
    return false;
  }
  *out = tf;
  return true;
}

TfTable Tabulate(const TransferFunction& tf, const VolumeInfo& info, uint32_t size) {
  TfTable t;
  t.size = size;
  t.value_lo = float(info.value_min);
  t.value_hi = float(info.value_max > info.value_min ? info.value_max : info.value_min + 1);
  t.rgba.resize(size_t(size) * 4);
  t.alpha_sum.resize(size_t(size) + 1);
  t.alpha_sum[0] = 0;
  for (uint32_t i = 0; i < size; ++i) {
    const double stored = t.value_lo + (double(t.value_hi) - t.value_lo) * i / (size - 1);
    double rgba[4];
    tf.Eval(stored * info.rescale_slope + info.rescale_intercept, rgba);
    for (int c = 0; c < 4; ++c) t.rgba[size_t(i) * 4 + c] = float(rgba[c]);
    t.alpha_sum[i + 1] = t.alpha_sum[i] + float(rgba[3]);
  }
  return t;
}

void CorrectedAlpha(const TfTable& t, float step0_mm, uint32_t levels, std::vector<float>* out) {
  out->resize(size_t(levels) * t.size);
  for (uint32_t l = 0; l < levels; ++l) {
    // Must equal the marcher's alpha_scale at that level (dt, float), so tables and the per
    // sample fallback agree.
    const double scale = double(step0_mm * float(1u << l));
    for (uint32_t i = 0; i < t.size; ++i) {
      const double a = std::min(double(t.rgba[4 * size_t(i) + 3]), 0.9999);
      (*out)[size_t(l) * t.size + i] = a > 0 ? float(1.0 - std::pow(1.0 - a, scale)) : 0.0f;
    }
  }
}

}  // namespace gvx

// Transfer functions: piecewise-linear colour/opacity over modality values (HU for CT), named
// presets for CT and MR, and their tabulation over a store's stored-value range into the table
// the ray marcher reads, with the prefix sum of opacity used for empty-space skipping.
// Opacity is per millimetre: a point's alpha is the opacity of 1 mm of that tissue, so a preset
// looks the same on scans of any voxel size (the marcher corrects it to its step length).
// Value types; not shared across threads while being built.
#pragma once

#include <string>
#include <vector>

#include "brickstore/core/volume_info.h"
#include "server/core/render_types.h"

namespace gvx {

struct TfPoint {
  double value;  // modality units (HU for CT)
  float r, g, b, a;
};

struct TransferFunction {
  std::string name;
  std::vector<TfPoint> points;  // sorted by value; constant extrapolation outside
  // Evaluates in double at a modality value (used by the reference renderer too).
  void Eval(double value, double rgba[4]) const;
};

// "ct-bone", "ct-soft-tissue", "ct-vessels", "ct-lung", "mr-default", "grayscale".
bool GetPreset(const std::string& name, const VolumeInfo& info, TransferFunction* out);
std::vector<std::string> PresetNames();

// The table: `size` entries uniformly over stored values [value_lo, value_hi].
struct TfTable {
  std::vector<float> rgba;       // 4 * size
  std::vector<float> alpha_sum;  // size + 1
  uint32_t size = 0;
  float value_lo = 0, value_hi = 1;
  TransferFunctionView View() const {
    const float scale = value_hi > value_lo ? float(size - 1) / (value_hi - value_lo) : 0.0f;
    return TransferFunctionView{rgba.data(), alpha_sum.data(), size, value_lo, value_hi, scale,
                                nullptr, 0};
  }
};

TfTable Tabulate(const TransferFunction& tf, const VolumeInfo& info, uint32_t size = 4096);

// The step-corrected opacity of every entry for levels [0, levels), for a level-0 step of
// step0_mm (level l steps 2^l times as far): level-major, levels * size floats (see
// TransferFunctionView::alpha_corr). The back ends keep one per (table, step).
constexpr uint32_t kCorrectedLevels = 8;
void CorrectedAlpha(const TfTable& t, float step0_mm, uint32_t levels, std::vector<float>* out);

}  // namespace gvx

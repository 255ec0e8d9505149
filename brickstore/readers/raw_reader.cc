// Raw input with a JSON sidecar (INPUT.json, or INPUT with its extension replaced by .json):
//   {"dims": [x, y, z], "dtype": "uint16", "spacing": [sx, sy, sz], "origin": [L, P, S],
//    "direction": [9 numbers, row-major, columns = voxel axes in LPS], "byte_order": "little",
//    "header_bytes": 0, "modality": "CT", "window": {"center": c, "width": w},
//    "rescale": {"slope": 1, "intercept": -1024}}   (stored value -> modality units, e.g. HU)
// dims and dtype are required; spacing defaults to 1, origin to 0, direction to identity.
#include <fstream>
#include <nlohmann/json.hpp>

#include "brickstore/readers/input.h"

namespace gvx {

Status OpenRawWithSidecar(const std::string& path, std::unique_ptr<SlabSource>* out) {
  std::string sidecar = path + ".json";
  std::ifstream f(sidecar);
  if (!f) {
    size_t dot = path.find_last_of('.');
    size_t slash = path.find_last_of('/');
    if (dot != std::string::npos && (slash == std::string::npos || dot > slash)) {
      sidecar = path.substr(0, dot) + ".json";
      f.open(sidecar);
    }
  }
  if (!f)
    return Status::Error(path + ": raw input needs a JSON sidecar (" + path +
                         ".json) with at least dims and dtype");
  nlohmann::json j;
  try {
    f >> j;
  } catch (const std::exception& e) {
    return Status::Error(sidecar + ": invalid JSON: " + e.what());
  }
  VolumeInfo info;
  info.source_format = "raw";
  bool big_endian = false;
  uint64_t header_bytes = 0;
  try {
    if (!j.contains("dims") || !j["dims"].is_array() || j["dims"].size() != 3)
      return Status::Error(sidecar + ": \"dims\" must be an array of 3 positive integers");
    for (int a = 0; a < 3; ++a) {
      // A whole number only: nlohmann would read 4.9 as 4.
      if (!j["dims"][a].is_number_integer())
        return Status::Error(sidecar + ": \"dims\" must be positive integers");
      int64_t d = j["dims"][a].get<int64_t>();
      if (d <= 0 || d > (1 << 20))
        return Status::Error(sidecar + ": \"dims\" must be positive integers");
      info.dims[a] = uint32_t(d);
    }
    if (!j.contains("dtype")) return Status::Error(sidecar + ": \"dtype\" is required");
    std::string dt = j["dtype"].get<std::string>();
    if (!ParseDType(dt, &info.dtype))
      return Status::Error(sidecar + ": unsupported dtype '" + dt +
                           "' (use uint8, int16, uint16 or float32)");
    double spacing[3] = {1, 1, 1}, origin[3] = {0, 0, 0};
    double dir[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
    // Exactly as many numbers as the geometry has: a fourth spacing (a 4-D pixdim copied over)
    // is an error, not dropped.
    auto numbers = [&](const char* key, size_t n) {
      return j[key].is_array() && j[key].size() == n;
    };
    if (j.contains("spacing")) {
      if (!numbers("spacing", 3))
        return Status::Error(sidecar + ": \"spacing\" must be an array of 3 positive numbers");
      for (int a = 0; a < 3; ++a) spacing[a] = j["spacing"][a].get<double>();
    }
    for (double s : spacing)
      if (!(s > 0)) return Status::Error(sidecar + ": \"spacing\" must be positive");
    if (j.contains("origin")) {
      if (!numbers("origin", 3))
        return Status::Error(sidecar + ": \"origin\" must be an array of 3 numbers");
      for (int a = 0; a < 3; ++a) origin[a] = j["origin"][a].get<double>();
    }
    if (j.contains("direction")) {
      if (!numbers("direction", 9))
        return Status::Error(sidecar + ": \"direction\" must have 9 numbers");
      for (int a = 0; a < 9; ++a) dir[a] = j["direction"][a].get<double>();
    }
    info.SetGeometry(spacing, origin, dir);
    if (j.contains("byte_order")) {
      std::string bo = j["byte_order"].get<std::string>();
      if (bo != "little" && bo != "big")
        return Status::Error(sidecar + ": \"byte_order\" must be \"little\" or \"big\"");
      big_endian = bo == "big";
    }
    if (j.contains("header_bytes")) {
      if (!j["header_bytes"].is_number_unsigned())  // nlohmann's uint64 of -5 is 2^64 - 5
        return Status::Error(sidecar + ": \"header_bytes\" must be a whole number >= 0");
      header_bytes = j["header_bytes"].get<uint64_t>();
    }
    if (j.contains("modality")) info.modality = j["modality"].get<std::string>();
    if (j.contains("description")) info.description = j["description"].get<std::string>();
    if (j.contains("rescale")) {
      info.rescale_slope = j["rescale"].value("slope", 1.0);
      info.rescale_intercept = j["rescale"].value("intercept", 0.0);
      if (info.rescale_slope == 0)
        return Status::Error(sidecar + ": \"rescale\".slope must be non-zero");
    }
    if (j.contains("window")) {
      info.has_window = true;
      info.window_center = j["window"].at("center").get<double>();
      info.window_width = j["window"].at("width").get<double>();
      // A width of 0 or less is no window (the renderers would ignore it): an error in the
      // sidecar, not a value to keep in the store.
      if (!(info.window_width > 0))
        return Status::Error(sidecar + ": \"window\" needs a width > 0");
    }
  } catch (const std::exception& e) {
    return Status::Error(sidecar + ": " + e.what());
  }
  std::unique_ptr<RawSlabSource> raw;
  GVX_RETURN_IF_ERROR(RawSlabSource::Open(path, info, big_endian, header_bytes, &raw));
  *out = std::move(raw);
  return Status::Ok();
}

}  // namespace gvx

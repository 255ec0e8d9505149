// ViewUpdate (gvx.render.v1, stored or modality units, patient coordinates) -> gvx::ViewParams
// (modality units, clip box as fractions of the volume). Named views and presets are resolved
// here with gvx::NamedView / gvx::GetPreset, exactly as gvx-snap resolves its options, so that
// a view sent by `python -m gvx_client snap` and the same options given to gvx-snap render the
// same image. Pure function; thread-safe.
#pragma once

#include <grpcpp/grpcpp.h>

#include <cstdint>

#include "gvx/render/v1/render.pb.h"
#include "server/core/renderer.h"

namespace gvx {

struct ViewLimits {
  uint32_t max_side = 8192;
  uint64_t max_pixels = 3840ull * 2160;
};

struct ViewRequest {
  ViewParams view;
  uint64_t sequence = 0;
  render::v1::Quality quality = render::v1::QUALITY_UNSPECIFIED;
  render::v1::ImageEncoding encoding = render::v1::IMAGE_ENCODING_UNSPECIFIED;
  int jpeg_quality = 80;
};

// The preset gvx-snap picks when none is named: ct-bone for CT-like data, else grayscale.
std::string DefaultPreset(const VolumeInfo& info);

// INVALID_ARGUMENT (with a message naming the field) for anything out of range.
grpc::Status ConvertView(const render::v1::ViewUpdate& u, const VolumeInfo& info,
                         const ViewLimits& limits, ViewRequest* out);

}  // namespace gvx

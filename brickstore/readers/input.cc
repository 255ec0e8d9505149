// Reader dispatch by path shape and extension, and the checks every input passes whatever its
// format, so that their errors name the input: a voxel-to-patient matrix that can be inverted,
// and float voxels that are finite. The pre-filter repeats both checks for sources that do not
// come through here.
#include "brickstore/readers/input.h"

#include <sys/stat.h>

#include <algorithm>
#include <cmath>
#include <cstdio>

namespace gvx {
namespace {
bool EndsWith(std::string s, const std::string& suffix) {
  std::transform(s.begin(), s.end(), s.begin(), ::tolower);
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

Status OpenByFormat(const std::string& path, const InputOptions& opt,
                    std::unique_ptr<SlabSource>* out) {
  struct stat st;
  if (stat(path.c_str(), &st) != 0) return Status::Error(path + ": no such file or folder");
  if (S_ISDIR(st.st_mode)) return OpenDicomFolder(path, opt, out);
  if (EndsWith(path, ".nii") || EndsWith(path, ".nii.gz")) return OpenNifti(path, opt, out);
  if (EndsWith(path, ".nrrd") || EndsWith(path, ".nhdr")) return OpenNrrd(path, opt, out);
  if (EndsWith(path, ".mha") || EndsWith(path, ".mhd")) return OpenMetaImage(path, opt, out);
  if (EndsWith(path, ".vdb")) return OpenVdb(path, opt, out);
  if (EndsWith(path, ".dcm")) return OpenDicomFolder(path, opt, out);
  return OpenRawWithSidecar(path, out);
}

// The renderers invert the voxel-to-patient matrix: it must be finite, every voxel axis must
// have a length (spacing), and the three axes must span a volume (not lie in one plane).
Status CheckGeometry(const std::string& path, const VolumeInfo& info) {
  const double* m = info.patient_matrix;
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 4; ++c)
      if (!std::isfinite(m[r * 4 + c]))
        return Status::Error(path + ": singular geometry: the voxel-to-patient matrix holds a "
                                    "non-finite number");
  const char* kAxis = "ijk";
  double length = 1;
  for (int c = 0; c < 3; ++c) {
    if (!(info.Spacing(c) > 0))
      return Status::Error(path + ": singular geometry: voxel axis " + kAxis[c] +
                           " has zero length (spacing 0 or a zero direction)");
    length *= info.Spacing(c);
  }
  const double det = m[0] * (m[5] * m[10] - m[6] * m[9]) - m[1] * (m[4] * m[10] - m[6] * m[8]) +
                     m[2] * (m[4] * m[9] - m[5] * m[8]);
  if (!(std::fabs(det) >= 1e-3 * length)) {
    char b[64];
    std::snprintf(b, sizeof b, "%.3g", std::fabs(det) / length);
    return Status::Error(path + ": singular geometry: the voxel axes (nearly) lie in one plane "
                                "(|determinant| / spacing product = " + b + ")");
  }
  return Status::Ok();
}

// Passes slabs through, refusing NaN and infinite float voxels with the input's name (a float
// store must hold finite values: ranges, means and transfer functions depend on it).
class FiniteCheckedSource : public SlabSource {
 public:
  FiniteCheckedSource(std::string path, std::unique_ptr<SlabSource> src)
      : path_(std::move(path)), src_(std::move(src)) {}
  const VolumeInfo& info() const override { return src_->info(); }
  std::vector<std::pair<std::string, std::string>> ExtraMetadata() const override {
    return src_->ExtraMetadata();
  }
  bool ReadAheadSafe() const override { return src_->ReadAheadSafe(); }
  Status ReadSlices(uint32_t z0, uint32_t count, void* dst) override {
    GVX_RETURN_IF_ERROR(src_->ReadSlices(z0, count, dst));
    const size_t slice = size_t(info().dims[0]) * info().dims[1];
    const float* v = static_cast<const float*>(dst);
    for (size_t i = 0; i < slice * count; ++i)
      if (!std::isfinite(v[i]))
        return Status::Error(path_ + ": input contains NaN or infinite values at slice " +
                             std::to_string(z0 + i / slice));
    return Status::Ok();
  }

 private:
  std::string path_;
  std::unique_ptr<SlabSource> src_;
};
}  // namespace

Status OpenInput(const std::string& path, const InputOptions& opt,
                 std::unique_ptr<SlabSource>* out) {
  std::unique_ptr<SlabSource> src;
  GVX_RETURN_IF_ERROR(OpenByFormat(path, opt, &src));
  GVX_RETURN_IF_ERROR(CheckGeometry(path, src->info()));
  if (src->info().dtype == DType::kFloat32)
    src.reset(new FiniteCheckedSource(path, std::move(src)));
  *out = std::move(src);
  return Status::Ok();
}

}  // namespace gvx

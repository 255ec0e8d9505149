// Reader dispatch by path shape and extension, and the checks every input passes whatever its
// format, so that their errors name the input: a voxel-to-patient matrix that can be inverted,
// and float voxels that are finite. The pre-filter repeats both checks for sources that do not
// come through here.
#include "brickstore/readers/input.h"

#include <dirent.h>
#include <sys/stat.h>

#include <algorithm>
#include <climits>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <vector>

#include "brickstore/core/cli_args.h"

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

// The renderers invert the voxel-to-patient matrix (GeometryProblem says what stops them).
Status CheckGeometry(const std::string& path, const VolumeInfo& info) {
  const std::string why = GeometryProblem(info);
  if (!why.empty()) return Status::Error(path + ": singular geometry: " + why);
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
std::string Dirname(const std::string& p) {
  const size_t slash = p.find_last_of('/');
  return slash == std::string::npos ? "." : slash == 0 ? "/" : p.substr(0, slash);
}

// The absolute path with every link resolved; "" when it cannot be resolved.
std::string Resolved(const std::string& p) {
  char buf[PATH_MAX];
  return realpath(p.c_str(), buf) ? std::string(buf) : std::string();
}
}  // namespace

Status CheckOutputIsNotInput(const std::string& input, const std::string& output) {
  struct stat out_st, in_st;
  const bool folder = stat(input.c_str(), &in_st) == 0 && S_ISDIR(in_st.st_mode);
  const bool dicom = folder || EndsWith(input, ".dcm");
  const bool exists = stat(output.c_str(), &out_st) == 0;
  if (dicom) {
    // Every file of the DICOM folder is part of the scan, or may be: each is parsed, and a
    // DICOMDIR names files below the folder too. A new store there would be parsed with the
    // slices by the next run over the folder, so the folder is no place for it either.
    const std::string dir = folder ? input : Dirname(input);
    const size_t slash = output.find_last_of('/');
    const std::string out_real =
        exists ? Resolved(output)
               : Resolved(Dirname(output)) + "/" +
                     (slash == std::string::npos ? output : output.substr(slash + 1));
    const std::string dir_real = Resolved(dir);
    if (!dir_real.empty() && out_real.compare(0, dir_real.size() + 1, dir_real + "/") == 0)
      return Status::Error("the output " + output + " is a file in the input's DICOM folder " +
                           dir + "; choose another name");
  }
  if (!exists) return Status::Ok();  // nothing there to replace
  auto refuse = [&](const std::string& p) {
    return Status::Error("the output " + output + " is the input file " + p +
                         "; choose another name");
  };
  std::vector<std::string> files = {input};
  if (dicom) {
    const std::string dir = folder ? input : Dirname(input);
    if (DIR* d = opendir(dir.c_str())) {  // hard links from elsewhere to its files
      while (const dirent* e = readdir(d)) files.push_back(dir + "/" + e->d_name);
      closedir(d);
    }
  } else if (EndsWith(input, ".nhdr") || EndsWith(input, ".nrrd")) {
    files.push_back(DetachedDataFile(input, true));
  } else if (EndsWith(input, ".mhd") || EndsWith(input, ".mha")) {
    files.push_back(DetachedDataFile(input, false));
  } else if (!EndsWith(input, ".nii") && !EndsWith(input, ".nii.gz") && !EndsWith(input, ".vdb")) {
    // Raw: the sidecar is INPUT.json, else INPUT with its extension replaced by .json.
    files.push_back(input + ".json");
    const size_t dot = input.find_last_of('.'), slash = input.find_last_of('/');
    if (dot != std::string::npos && (slash == std::string::npos || dot > slash))
      files.push_back(input.substr(0, dot) + ".json");
  }
  for (const std::string& p : files)
    if (!p.empty() && SameFile(p, output)) return refuse(p);
  return Status::Ok();
}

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

// Reader dispatch by path shape and extension.
#include "brickstore/readers/input.h"

#include <sys/stat.h>

#include <algorithm>

namespace gvx {
namespace {
bool EndsWith(std::string s, const std::string& suffix) {
  std::transform(s.begin(), s.end(), s.begin(), ::tolower);
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}
}  // namespace

Status OpenInput(const std::string& path, const InputOptions& opt,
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

}  // namespace gvx

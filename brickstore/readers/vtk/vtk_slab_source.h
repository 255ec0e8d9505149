// A SlabSource over a VTK image reader (NIfTI, NRRD, MetaImage), plus the small VTK glue the
// readers in this folder share: an observer that turns VTK error events into Status messages
// (instead of text on stderr) and the mapping of VTK scalar types onto InType.
//
// Slabs are read with UpdateExtent, so a reader that honours extents (uncompressed NIfTI, raw
// NRRD, uncompressed MetaImage) reads only the slices asked for; a reader that can only produce
// the whole image (gzip-compressed files) is updated once, whole, at open, and later extents are
// served from its cached output. Not thread-safe: one thread drives a source (SlabSource rule).
#pragma once

#include <vtkCommand.h>
#include <vtkImageAlgorithm.h>
#include <vtkSmartPointer.h>
#include <vtkType.h>

#include <memory>
#include <string>

#include "brickstore/core/slab_source.h"
#include "brickstore/readers/convert.h"

namespace gvx {

// Collects the text of VTK ErrorEvents raised by the object it observes.
class VtkErrorCatcher : public vtkCommand {
 public:
  static VtkErrorCatcher* New() { return new VtkErrorCatcher; }
  void Execute(vtkObject*, unsigned long event, void* data) override {
    if (event == vtkCommand::ErrorEvent || event == vtkCommand::WarningEvent) {
      std::string m = data ? static_cast<const char*>(data) : "unknown error";
      while (!m.empty() && (m.back() == '\n' || m.back() == ' ')) m.pop_back();
      // VTK prefixes "ERROR: In FILE, line N\nvtkClass (0x..): "; keep the last line.
      size_t nl = m.find_last_of('\n');
      if (nl != std::string::npos) m = m.substr(nl + 1);
      if (event == vtkCommand::ErrorEvent) {
        if (!errors.empty()) errors += "; ";
        errors += m;
      }
    }
  }
  void Watch(vtkObject* o) {
    // Errors reach the user as Status messages; VTK's own console log would only repeat them.
    vtkObject::GlobalWarningDisplayOff();
    o->AddObserver(vtkCommand::ErrorEvent, this);
    o->AddObserver(vtkCommand::WarningEvent, this);
  }
  bool failed() const { return !errors.empty(); }
  std::string errors;
};

// Maps a VTK scalar type to InType; false for types GVX cannot take (64-bit ints, etc.).
bool VtkToInType(int vtk_type, InType* out);

struct VtkVolumeSetup {
  std::string path;
  vtkSmartPointer<vtkImageAlgorithm> reader;
  vtkSmartPointer<VtkErrorCatcher> catcher;
  InType in_type = InType::kUInt8;
  bool flip_z = false;        // VTK slice K holds file slice nz-1-K (NIfTI qfac = -1)
  bool read_whole = false;    // update the whole image once at open (compressed files)
  double slope = 1.0, inter = 0.0;
  VolumeInfo info;            // dims and geometry filled; dtype chosen by Open
};

class VtkVolumeSource : public SlabSource {
 public:
  // Checks the reader's output against `setup` (components, type), picks the output dtype
  // (pre-scanning the values when the rule needs the range), and reads whole if asked.
  static Status Open(VtkVolumeSetup setup, std::unique_ptr<SlabSource>* out);
  const VolumeInfo& info() const override { return s_.info; }
  Status ReadSlices(uint32_t z0, uint32_t count, void* dst) override;

 private:
  explicit VtkVolumeSource(VtkVolumeSetup s) : s_(std::move(s)) {}
  // Updates the reader for file slices [k0, k1] and returns its output's scalar pointer of
  // file slice k through Slice().
  Status Update(int k0, int k1);
  const void* Slice(int k) const;
  VtkVolumeSetup s_;
};

}  // namespace gvx

// DICOM series reader on vtk-dicom (GDCM underneath for compressed transfer syntaxes).
//
// INPUT is a folder, or one file of the wanted series (its folder is scanned and the series that
// holds the file is taken). vtkDICOMDirectory groups the files into series; with several series
// and no choice, the error lists them by number, modality, description and image count (never
// UIDs or patient data). gvx-prefilter --series <SeriesNumber> selects one (InputOptions).
//
// Geometry: every image (file, frame) gives ImagePositionPatient / ImageOrientationPatient (per
// frame for enhanced multi-frame files, through the functional groups). Images are sorted by
// position along the slice normal n = row x column; the slice step comes from the positions, never
// from SliceThickness. Voxel i runs along the DICOM row direction (the Columns index), j along the
// column direction (the Rows index, top row first), k along increasing n. So the patient matrix
// has columns row*dx, col*dy, step, and origin = IPP of the first sorted slice (DICOM is LPS).
// A series whose slices share one position (a single image or a multi-frame file without
// per-frame positions) uses SpacingBetweenSlices, else 1 mm, along n; several files without any
// position are refused (nothing orders or places them). Orientation, PixelSpacing
// and the presence of positions must agree across the series; a folder where they differ is an
// error naming the odd file, never a silently re-sorted or re-spaced volume.
//
// De-identification: descriptions are copied with every patient name component and the ID
// removed, matched case-insensitively on UTF-8 after vtk-dicom's case folding (so MÜLLER also
// removes "Müller").
//
// Values: RescaleSlope/Intercept are applied per image (CT becomes HU): int16 when the rescaled
// range of the stored bits fits, uint16 likewise, float32 when a slope or intercept is fractional.
//
// Out-of-core: each slab reads only the files that hold its slices (a multi-frame file is read
// whole, once, and kept while the next slab needs it). Not thread-safe (one driver thread).
#include <sys/stat.h>
#include <vtkDICOMCharacterSet.h>
#include <vtkDICOMDictHash.h>
#include <vtkDICOMDirectory.h>
#include <vtkDICOMItem.h>
#include <vtkDICOMMetaData.h>
#include <vtkDICOMParser.h>
#include <vtkDICOMReader.h>
#include <vtkDICOMValue.h>
#include <vtkImageData.h>
#include <vtkIntArray.h>
#include <vtkPointData.h>
#include <vtkStringArray.h>

#include <algorithm>
#include <cctype>
#include <climits>
#include <cmath>
#include <cstdlib>
#include <map>
#include <set>
#include <vector>

#include "brickstore/readers/input.h"
#include "brickstore/readers/vtk/vtk_slab_source.h"

namespace gvx {
namespace {

std::string Real(const std::string& p) {
  char* r = realpath(p.c_str(), nullptr);
  if (!r) return p;
  std::string s = r;
  free(r);
  return s;
}

std::string Fmt(double v) {
  char b[48];
  std::snprintf(b, sizeof b, "%.6g", v);
  return b;
}

std::string Str(const vtkDICOMValue& v) { return v.IsValid() ? v.AsUTF8String() : std::string(); }

struct Image {
  int file = 0, frame = 0;
  double pos[3] = {0, 0, 0};
  double iop[6] = {1, 0, 0, 0, 1, 0};
  double proj = 0;
  double slope = 1, inter = 0;
  bool has_pos = false, has_iop = false;
  int spacing_values = 0;  // PixelSpacing: row spacing, column spacing
  double spacing[2] = {1, 1};
};

// Length of the UTF-8 sequence that starts with byte c (1 for a stray continuation byte).
size_t Utf8Length(unsigned char c) {
  if (c < 0x80) return 1;
  if ((c & 0xE0) == 0xC0) return 2;
  if ((c & 0xF0) == 0xE0) return 3;
  if ((c & 0xF8) == 0xF0) return 4;
  return 1;
}

// Replaces every case-insensitive occurrence of `part` in `text` (both UTF-8) with "[removed]".
// Case folding is vtk-dicom's (Latin, Greek, Cyrillic), one character at a time, so that a match
// in the folded text maps back onto whole characters of the original.
std::string RemoveFolded(const std::string& text, const std::string& part) {
  const vtkDICOMCharacterSet utf8(vtkDICOMCharacterSet::ISO_IR_192);
  const std::string needle = utf8.CaseFoldedUTF8(part);
  if (needle.empty()) return text;
  std::string folded;
  std::map<size_t, size_t> orig_at;  // folded offset of each character start -> original offset
  for (size_t o = 0; o < text.size();) {
    const size_t n = std::min(Utf8Length(static_cast<unsigned char>(text[o])), text.size() - o);
    orig_at[folded.size()] = o;
    folded += utf8.CaseFoldedUTF8(text.data() + o, n);
    o += n;
  }
  orig_at[folded.size()] = text.size();
  std::string out;
  size_t copied = 0, from = 0, at;
  while ((at = folded.find(needle, from)) != std::string::npos) {
    auto a = orig_at.find(at), b = orig_at.find(at + needle.size());
    if (a == orig_at.end() || b == orig_at.end()) {  // not on character boundaries
      from = at + 1;
      continue;
    }
    out += text.substr(copied, a->second - copied) + "[removed]";
    copied = b->second;
    from = at + needle.size();  // past the match: the replacement is never searched again
  }
  return out + text.substr(copied);
}

// What Deidentify looks for in free text: the patient's names, IDs and birth date, as UTF-8
// (vtk-dicom converts from the SpecificCharacterSet).
struct PatientIdentifiers {
  std::vector<std::string> names;  // PatientName, OtherPatientNames, PatientBirthName, ...
  std::vector<std::string> ids;    // PatientID, OtherPatientIDs, AccessionNumber
  std::string birth_date;          // PatientBirthDate (YYYYMMDD) or empty
};

PatientIdentifiers IdentifiersOf(vtkDICOMMetaData* md) {
  PatientIdentifiers p;
  if (!md) return p;
  for (const DC::EnumType t : {DC::PatientName, DC::OtherPatientNames, DC::PatientBirthName,
                               DC::PatientMotherBirthName})
    p.names.push_back(Str(md->Get(0, t)));
  for (const DC::EnumType t : {DC::PatientID, DC::OtherPatientIDs, DC::AccessionNumber})
    p.ids.push_back(Str(md->Get(0, t)));
  p.birth_date = Str(md->Get(0, DC::PatientBirthDate));
  return p;
}

// Appends the pieces of `value` between separators that are 2 characters or longer.
void AppendWords(const std::string& value, bool (*is_separator)(unsigned char),
                 std::vector<std::string>* out) {
  std::string cur;
  size_t chars = 0;
  for (char c : value + " ") {
    const unsigned char u = static_cast<unsigned char>(c);
    if (is_separator(u)) {
      if (chars >= 2) out->push_back(cur);
      cur.clear();
      chars = 0;
    } else {
      cur += c;
      if ((u & 0xC0) != 0x80) ++chars;
    }
  }
}

// Removes the patient's identifiers from free text (descriptions are copied otherwise):
// - each word of every name, split at any ASCII space or punctuation: the ^ and = of DICOM
//   person names and the commas, dots and hyphens of hand-typed ones ("DOE, JANE");
// - every ID whole, and each of its values (IDs keep their own punctuation: "PID-12345");
// - the birth date as YYYYMMDD and in the ways people type it (1970-01-31, 31.01.1970,
//   01/31/1970, ...).
// Matching ignores case and word boundaries, so it may remove more than the identifier itself.
// Text that vtk-dicom could not convert (U+FFFD replacement characters) cannot be matched
// reliably, so it is dropped.
std::string Deidentify(std::string text, const PatientIdentifiers& p) {
  static const char kReplacement[] = "\xEF\xBF\xBD";
  std::vector<std::string> needles;
  for (const std::string& n : p.names)
    AppendWords(n, [](unsigned char c) { return c < 0x80 && (std::isspace(c) || std::ispunct(c)); },
                &needles);
  for (const std::string& id : p.ids) {
    std::string trimmed = id;
    while (!trimmed.empty() && trimmed.back() == ' ') trimmed.pop_back();
    if (trimmed.size() >= 2) needles.push_back(trimmed);
    AppendWords(id, [](unsigned char c) { return c == '\\' || (c < 0x80 && std::isspace(c)); },
                &needles);
  }
  const std::string& d = p.birth_date;
  const auto digit = [](char c) { return std::isdigit(static_cast<unsigned char>(c)) != 0; };
  if (d.size() >= 8 && std::all_of(d.begin(), d.begin() + 8, digit)) {
    const std::string y = d.substr(0, 4), m = d.substr(4, 2), dd = d.substr(6, 2);
    needles.push_back(y + m + dd);
    for (const char* sep : {"-", ".", "/", " "}) {
      needles.push_back(y + sep + m + sep + dd);
      needles.push_back(dd + sep + m + sep + y);
      needles.push_back(m + sep + dd + sep + y);
    }
    needles.push_back(dd + m + y);
  }
  for (const std::string& n : needles)
    if (n.find(kReplacement) != std::string::npos) return std::string();
  if (text.find(kReplacement) != std::string::npos) return std::string();
  // Longest first, so that a whole value goes before a shorter piece of it could split it.
  std::stable_sort(needles.begin(), needles.end(),
                   [](const std::string& a, const std::string& b) { return a.size() > b.size(); });
  for (const std::string& n : needles) text = RemoveFolded(text, n);
  return text;
}

class DicomSource : public SlabSource {
 public:
  const VolumeInfo& info() const override { return info_; }
  std::vector<std::pair<std::string, std::string>> ExtraMetadata() const override { return extra_; }
  Status ReadSlices(uint32_t z0, uint32_t count, void* dst) override;

  std::string folder_;
  std::vector<std::string> files_;
  std::vector<Image> images_;  // sorted along the normal: images_[k] is slice k
  InType in_type_ = InType::kUInt16;
  VolumeInfo info_;
  std::vector<std::pair<std::string, std::string>> extra_;

 private:
  vtkSmartPointer<vtkDICOMReader> reader_;
  vtkSmartPointer<VtkErrorCatcher> catcher_;
  std::vector<int> reader_files_;           // file indices the current reader holds
  std::map<std::pair<int, int>, int> slot_;  // (file, frame) -> slice of the reader's output
};

Status DicomSource::ReadSlices(uint32_t z0, uint32_t count, void* dst) {
  const size_t slice_voxels = size_t(info_.dims[0]) * info_.dims[1];
  const size_t slice_bytes = slice_voxels * DTypeSize(info_.dtype);
  std::vector<int> need;
  for (uint32_t k = z0; k < z0 + count; ++k) need.push_back(images_[k].file);
  std::sort(need.begin(), need.end());
  need.erase(std::unique(need.begin(), need.end()), need.end());
  bool have_all = reader_ != nullptr;
  for (int f : need)
    if (!std::binary_search(reader_files_.begin(), reader_files_.end(), f)) have_all = false;
  if (!have_all) {
    reader_ = vtkSmartPointer<vtkDICOMReader>::New();
    catcher_ = vtkSmartPointer<VtkErrorCatcher>::New();
    catcher_->Watch(reader_);
    auto names = vtkSmartPointer<vtkStringArray>::New();
    for (int f : need) names->InsertNextValue(files_[f]);
    reader_->SetFileNames(names);
    reader_->SortingOff();
    reader_->SetMemoryRowOrderToFileNative();
    reader_->AutoRescaleOff();
    reader_->TimeAsVectorOff();
    reader_->Update();
    std::string bad = need.size() == 1 ? files_[need[0]] : folder_;
    if (catcher_->failed() || reader_->GetErrorCode() != 0) {
      std::string msg = catcher_->errors;
      reader_ = nullptr;
      return Status::Error(bad + ": cannot read pixel data (truncated or damaged file?): " + msg);
    }
    vtkImageData* img = reader_->GetOutput();
    InType t;
    if (img->GetNumberOfScalarComponents() != 1 || !VtkToInType(img->GetScalarType(), &t) ||
        t != in_type_) {
      reader_ = nullptr;
      return Status::Error(bad + ": unsupported data type: pixel data decode to " +
                           std::string(img->GetScalarTypeAsString()) + " with " +
                           std::to_string(img->GetNumberOfScalarComponents()) + " components");
    }
    int* ext = img->GetExtent();
    slot_.clear();
    vtkIntArray* fa = reader_->GetFileIndexArray();
    vtkIntArray* fr = reader_->GetFrameIndexArray();
    for (int z = ext[4]; z <= ext[5]; ++z)
      slot_[{need[fa->GetComponent(z, 0)], fr->GetComponent(z, 0)}] = z;
    reader_files_ = need;
  }
  vtkImageData* img = reader_->GetOutput();
  for (uint32_t i = 0; i < count; ++i) {
    const Image& im = images_[z0 + i];
    auto it = slot_.find({im.file, im.frame});
    if (it == slot_.end())
      return Status::Error(files_[im.file] + ": frame " + std::to_string(im.frame) +
                           " missing from the decoded pixel data");
    ConvertVoxels(in_type_, img->GetScalarPointer(0, 0, it->second), slice_voxels, im.slope,
                  im.inter, info_.dtype, static_cast<uint8_t*>(dst) + i * slice_bytes);
  }
  return Status::Ok();
}

std::string SeriesLabel(vtkDICOMDirectory* dir, int s) {
  vtkDICOMMetaData* md = dir->GetMetaDataForSeries(s);
  const vtkDICOMItem& rec = dir->GetSeriesRecord(s);
  std::string number = Str(rec.Get(DC::SeriesNumber));
  std::string mod = Str(rec.Get(DC::Modality));
  std::string desc = Str(rec.Get(DC::SeriesDescription));
  if (md) {
    if (number.empty()) number = Str(md->Get(DC::SeriesNumber));
    if (mod.empty()) mod = Str(md->Get(DC::Modality));
    if (desc.empty()) desc = Str(md->Get(DC::SeriesDescription));
  }
  desc = Deidentify(desc, IdentifiersOf(md));
  vtkStringArray* f = dir->GetFileNamesForSeries(s);
  return "series number " + (number.empty() ? std::string("?") : number) + " (" +
         (mod.empty() ? std::string("?") : mod) + ", '" + desc + "', " +
         std::to_string(f ? f->GetNumberOfValues() : 0) + " files)";
}

bool InTypeOf(int bits, int signed_rep, InType* t) {
  if (bits == 8) *t = signed_rep ? InType::kInt8 : InType::kUInt8;
  else if (bits == 16) *t = signed_rep ? InType::kInt16 : InType::kUInt16;
  else if (bits == 32) *t = signed_rep ? InType::kInt32 : InType::kUInt32;
  else return false;
  return true;
}

}  // namespace

Status OpenDicomFolder(const std::string& path, const InputOptions& opt,
                       std::unique_ptr<SlabSource>* out) {
  struct stat st;
  if (stat(path.c_str(), &st) != 0) return Status::Error(path + ": no such file or folder");
  std::string folder = path, chosen;
  if (!S_ISDIR(st.st_mode)) {
    chosen = Real(path);
    size_t slash = chosen.find_last_of('/');
    folder = slash == std::string::npos ? "." : chosen.substr(0, slash);
  }
  auto dir = vtkSmartPointer<vtkDICOMDirectory>::New();
  auto dcatch = vtkSmartPointer<VtkErrorCatcher>::New();
  dcatch->Watch(dir);
  dir->SetDirectoryName(folder.c_str());
  dir->SetScanDepth(1);
  dir->Update();
  const int nseries = dir->GetNumberOfSeries();
  if (nseries == 0)
    return Status::Error(path + ": no DICOM images found" +
                         (dcatch->failed() ? " (" + dcatch->errors + ")" : std::string()));
  int pick = -1;
  const char* wanted = opt.dicom_series.c_str();
  if (!chosen.empty()) {
    for (int s = 0; s < nseries && pick < 0; ++s) {
      vtkStringArray* f = dir->GetFileNamesForSeries(s);
      for (vtkIdType i = 0; i < f->GetNumberOfValues(); ++i)
        if (Real(f->GetValue(i)) == chosen) { pick = s; break; }
    }
    if (pick < 0) return Status::Error(path + ": not a readable DICOM image");
  } else if (*wanted) {
    for (int s = 0; s < nseries; ++s) {
      vtkDICOMMetaData* md = dir->GetMetaDataForSeries(s);
      std::string num = md ? Str(md->Get(DC::SeriesNumber)) : "";
      if (num == wanted) {
        if (pick >= 0)
          return Status::Error(folder + ": --series " + wanted +
                               " matches several series; pass one file of the series instead");
        pick = s;
      }
    }
    if (pick < 0) return Status::Error(folder + ": no series with number " + wanted);
  } else if (nseries == 1) {
    pick = 0;
  } else {
    std::string list;
    for (int s = 0; s < nseries; ++s) list += "\n  " + SeriesLabel(dir, s);
    return Status::Error(folder + ": mixed series: the folder holds " + std::to_string(nseries) +
                         " DICOM series; choose one with --series <series number>, or pass one of "
                         "its files as INPUT:" + list);
  }

  std::unique_ptr<DicomSource> src(new DicomSource());
  src->folder_ = folder;
  vtkStringArray* names = dir->GetFileNamesForSeries(pick);
  for (vtkIdType i = 0; i < names->GetNumberOfValues(); ++i) src->files_.push_back(names->GetValue(i));

  // A file cut short, or one whose NumberOfFrames its pixel data cannot hold, fails here, named,
  // before the series-wide header read below: vtk-dicom enumerates every frame there (10^8
  // frames claimed by a 60-byte slice took minutes and gigabytes).
  for (const std::string& f : src->files_) {
    auto p = vtkSmartPointer<vtkDICOMParser>::New();
    auto one = vtkSmartPointer<vtkDICOMMetaData>::New();
    p->SetFileName(f.c_str());
    p->SetMetaData(one);
    p->Update();
    if (p->GetErrorCode() != 0 || !p->GetPixelDataFound())
      return Status::Error(f + ": truncated or damaged DICOM file (no complete pixel data element)");
    // Command elements (group 0000) belong to network messages, not to a file's data set;
    // vtk-dicom 0.8's reader crashed (SIGSEGV) on one in any file of a series but the first.
    for (auto e = one->Begin(); e != one->End(); ++e)
      if (e->GetTag().GetGroup() == 0x0000) {
        char tag[16];
        std::snprintf(tag, sizeof tag, "(%04X,%04X)", e->GetTag().GetGroup(),
                      e->GetTag().GetElement());
        return Status::Error(f + ": damaged DICOM file: a command element " + tag +
                             " in the data set");
      }
    const int64_t frames = std::max(1, one->Get(DC::NumberOfFrames).AsInt());
    const int64_t have = p->GetFileSize() - p->GetFileOffset();
    const unsigned int vl = p->GetPixelDataVL();
    if (vl != 0xffffffffu) {  // native (uncompressed) pixel data: its length is known
      const int rows = one->Get(DC::Rows).AsInt(), cols = one->Get(DC::Columns).AsInt();
      const int bits = one->Get(DC::BitsAllocated).AsInt();
      const int64_t expect = int64_t(rows) * cols * frames * (bits / 8);
      if (have < int64_t(vl))
        return Status::Error(f + ": truncated: the pixel data element declares " +
                             std::to_string(vl) + " bytes but only " + std::to_string(have) +
                             " remain in the file");
      if (int64_t(vl) < expect)
        return Status::Error(f + ": dims disagree with the file size: " + std::to_string(frames) +
                             " frames of " + std::to_string(cols) + "x" + std::to_string(rows) +
                             " " + std::to_string(bits) + "-bit pixels need " +
                             std::to_string(expect) + " bytes, the pixel data holds " +
                             std::to_string(vl));
    } else if (frames > have / 8) {  // encapsulated: an item (8 bytes or more) per frame
      return Status::Error(f + ": NumberOfFrames " + std::to_string(frames) +
                           " is more frames than the " + std::to_string(have) +
                           " bytes of encapsulated pixel data can hold (8 bytes or more each)");
    }
  }
  // Headers of every file (no pixels yet): vtkDICOMReader parses them and enumerates frames.
  auto info_reader = vtkSmartPointer<vtkDICOMReader>::New();
  auto icatch = vtkSmartPointer<VtkErrorCatcher>::New();
  icatch->Watch(info_reader);
  info_reader->SetFileNames(names);
  info_reader->SortingOff();
  info_reader->SetMemoryRowOrderToFileNative();
  info_reader->AutoRescaleOff();
  info_reader->TimeAsVectorOff();
  info_reader->UpdateInformation();
  if (icatch->failed() || info_reader->GetErrorCode() != 0)
    return Status::Error(folder + ": cannot read the DICOM headers: " + icatch->errors);
  vtkDICOMMetaData* md = info_reader->GetMetaData();

  // Pixel module, identical across the series.
  const int rows = md->Get(0, DC::Rows).AsInt(), cols = md->Get(0, DC::Columns).AsInt();
  const int bits = md->Get(0, DC::BitsAllocated).AsInt();
  const int stored = md->Has(DC::BitsStored) ? md->Get(0, DC::BitsStored).AsInt() : bits;
  const int rep = md->Get(0, DC::PixelRepresentation).AsInt();
  const int spp = md->Has(DC::SamplesPerPixel) ? md->Get(0, DC::SamplesPerPixel).AsInt() : 1;
  if (rows <= 0 || cols <= 0) return Status::Error(src->files_[0] + ": no Rows/Columns (not an image)");
  if (spp != 1)
    return Status::Error(src->files_[0] + ": unsupported data type: " + std::to_string(spp) +
                         " samples per pixel (" + Str(md->Get(0, DC::PhotometricInterpretation)) +
                         "); only grey-scale images are supported");
  if (md->Has(DC::FloatPixelData) || md->Has(DC::DoubleFloatPixelData) ||
      !InTypeOf(bits, rep, &src->in_type_))
    return Status::Error(src->files_[0] + ": unsupported data type: BitsAllocated " +
                         std::to_string(bits) + " / PixelRepresentation " + std::to_string(rep));
  for (size_t f = 0; f < src->files_.size(); ++f) {
    if (md->Get(int(f), DC::Rows).AsInt() != rows || md->Get(int(f), DC::Columns).AsInt() != cols ||
        md->Get(int(f), DC::BitsAllocated).AsInt() != bits ||
        md->Get(int(f), DC::PixelRepresentation).AsInt() != rep)
      return Status::Error(src->files_[f] + ": image size or pixel type differs from " +
                           src->files_[0] + " within one series");
  }

  // One Image per (file, frame), with its own position, orientation and rescale.
  vtkIntArray* fa = info_reader->GetFileIndexArray();
  vtkIntArray* fr = info_reader->GetFrameIndexArray();
  std::vector<Image>& images = src->images_;
  for (vtkIdType z = 0; z < fa->GetNumberOfTuples(); ++z) {
    Image im;
    im.file = fa->GetComponent(z, 0);
    im.frame = fr->GetComponent(z, 0);
    const vtkDICOMValue& ipp = md->Get(im.file, im.frame, DC::ImagePositionPatient);
    const vtkDICOMValue& iop = md->Get(im.file, im.frame, DC::ImageOrientationPatient);
    const vtkDICOMValue& ps = md->Get(im.file, im.frame, DC::PixelSpacing);
    if (ipp.GetNumberOfValues() == 3) {
      for (int a = 0; a < 3; ++a) im.pos[a] = ipp.GetDouble(a);
      im.has_pos = true;
    }
    if (iop.GetNumberOfValues() == 6) {
      for (int a = 0; a < 6; ++a) im.iop[a] = iop.GetDouble(a);
      im.has_iop = true;
    }
    if (ps.GetNumberOfValues() == 2) {
      im.spacing_values = 2;
      for (int a = 0; a < 2; ++a) im.spacing[a] = ps.GetDouble(a);
    }
    const vtkDICOMValue& sl = md->Get(im.file, im.frame, DC::RescaleSlope);
    const vtkDICOMValue& ic = md->Get(im.file, im.frame, DC::RescaleIntercept);
    if (sl.IsValid() && sl.GetNumberOfValues() > 0) im.slope = sl.AsDouble();
    if (ic.IsValid() && ic.GetNumberOfValues() > 0) im.inter = ic.AsDouble();
    if (!(std::isfinite(im.slope) && im.slope != 0)) { im.slope = 1; im.inter = 0; }
    images.push_back(im);
  }
  if (images.empty()) return Status::Error(folder + ": the series holds no images");
  const std::string& f0 = src->files_[images[0].file];
  const double* rdir = images[0].iop;
  const double* cdir = images[0].iop + 3;
  // Positions place the slices: either every image has one, or none has (a single image, or a
  // multi-frame file without per-frame positions, stacked in frame order). A series with a few
  // images lacking it would be sorted wrongly, so it is refused.
  size_t with_pos = 0;
  for (const Image& im : images) with_pos += im.has_pos ? 1 : 0;
  const bool positions_known = with_pos == images.size();
  if (with_pos > 0 && !positions_known)
    for (const Image& im : images)
      if (!im.has_pos)
        return Status::Error(src->files_[im.file] + ": no ImagePositionPatient" +
                             (im.frame > 0 ? " (frame " + std::to_string(im.frame) + ")" : "") +
                             ", while other images of the series have one: the slice cannot be "
                             "placed (inconsistent DICOM folder)");
  // Frames of one file have an order of their own; separate files without positions do not:
  // stacking them in the directory's order along +n would pick their order, their head-foot
  // direction and their origin for them.
  if (with_pos == 0 && src->files_.size() > 1)
    return Status::Error(folder + ": no ImagePositionPatient in any of the " +
                         std::to_string(src->files_.size()) +
                         " files of the series: the slices cannot be ordered or placed");
  for (const Image& im : images) {
    for (int a = 0; a < 6; ++a)
      if (std::fabs(im.iop[a] - images[0].iop[a]) > 1e-4)
        return Status::Error(src->files_[im.file] + ": ImageOrientationPatient differs from " + f0 +
                             " within one series (inconsistent DICOM folder)");
    bool same_spacing = im.spacing_values == images[0].spacing_values;
    for (int a = 0; a < 2 && same_spacing; ++a)
      same_spacing = std::fabs(im.spacing[a] - images[0].spacing[a]) <= 1e-4;
    if (!same_spacing)
      return Status::Error(src->files_[im.file] + ": PixelSpacing differs from " + f0 +
                           " within one series (inconsistent DICOM folder)");
  }
  double dotrc = rdir[0] * cdir[0] + rdir[1] * cdir[1] + rdir[2] * cdir[2];
  double nr = std::sqrt(rdir[0] * rdir[0] + rdir[1] * rdir[1] + rdir[2] * rdir[2]);
  double nc = std::sqrt(cdir[0] * cdir[0] + cdir[1] * cdir[1] + cdir[2] * cdir[2]);
  if (std::fabs(dotrc) > 1e-3 || std::fabs(nr - 1) > 1e-3 || std::fabs(nc - 1) > 1e-3)
    return Status::Error(f0 + ": ImageOrientationPatient is not two orthogonal unit vectors "
                              "(non-orthogonal or sheared image plane)");
  double n[3] = {rdir[1] * cdir[2] - rdir[2] * cdir[1], rdir[2] * cdir[0] - rdir[0] * cdir[2],
                 rdir[0] * cdir[1] - rdir[1] * cdir[0]};
  for (Image& im : images) im.proj = im.pos[0] * n[0] + im.pos[1] * n[1] + im.pos[2] * n[2];
  std::stable_sort(images.begin(), images.end(),
                   [](const Image& a, const Image& b) { return a.proj < b.proj; });

  // Defaults the file does not state are kept as notes (VolumeInfo::notes), never silently.
  if (images[0].spacing_values == 0)
    src->info_.notes.push_back("no PixelSpacing: 1 mm pixels assumed (distances in the slice "
                               "plane are not in mm)");
  if (!images[0].has_iop)
    src->info_.notes.push_back("no ImageOrientationPatient: axial slices assumed (rows along "
                               "patient left, columns along posterior)");
  const double dy = images[0].spacing[0];  // spacing between rows
  const double dx = images[0].spacing[1];  // spacing between columns
  if (!(dx > 0 && dy > 0)) return Status::Error(f0 + ": invalid PixelSpacing");
  double step[3] = {n[0], n[1], n[2]};
  const size_t count = images.size();
  bool stacked = count == 1 || !positions_known;
  if (!stacked) {
    bool all_same = std::fabs(images.back().proj - images.front().proj) < 1e-4;
    if (all_same && src->files_.size() == 1) stacked = true;  // multi-frame, one position
  }
  if (stacked) {
    // Per (file, frame): vtk-dicom looks in the frame's and the shared functional groups (an
    // enhanced file keeps it in PixelMeasuresSequence), then in the dataset itself.
    const vtkDICOMValue& sbs =
        md->Get(images[0].file, images[0].frame, DC::SpacingBetweenSlices);
    const bool have_sbs = sbs.IsValid() && sbs.AsDouble() > 0;
    double dz = have_sbs ? sbs.AsDouble() : 1.0;
    if (!have_sbs && count > 1)
      src->info_.notes.push_back("no slice positions and no SpacingBetweenSlices: slices 1 mm "
                                 "apart assumed (distances across slices are not in mm)");
    for (int a = 0; a < 3; ++a) step[a] = n[a] * dz;
    if (!positions_known || count > 1)
      for (size_t k = 0; k < count; ++k)
        for (int a = 0; a < 3; ++a) images[k].pos[a] = images[0].pos[a] + step[a] * double(k);
  } else {
    std::vector<double> gaps;
    for (size_t k = 1; k < count; ++k) gaps.push_back(images[k].proj - images[k - 1].proj);
    std::vector<double> sorted = gaps;
    std::sort(sorted.begin(), sorted.end());
    const double median = sorted[sorted.size() / 2];
    for (size_t k = 1; k < count; ++k) {
      const Image& a = images[k - 1];
      const Image& b = images[k];
      if (gaps[k - 1] < 1e-4)
        return Status::Error(src->files_[b.file] + ": duplicate slice position (same "
                                                   "ImagePositionPatient as " +
                             src->files_[a.file] + "); several acquisitions in one series?");
    }
    // Each slice is held to its place on the even stack that the matrix describes, within
    // kPlaceTol (or 0.1 % of the step): that bounds the error of every voxel's position, however
    // many slices, and passes positions written to a few decimals (DS values rounded to 0.01 mm
    // are up to 0.009 mm off along an oblique normal). Judging each gap against the median
    // instead refused such series and let small deviations add up along a long one.
    constexpr double kPlaceTol = 0.02;  // mm
    const double tol = std::max(kPlaceTol, 1e-3 * median);
    const double dz_mean = (images.back().proj - images.front().proj) / double(count - 1);
    const double n_len = std::sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]);
    for (size_t k = 1; k < count; ++k) {
      // The stack must run along the normal: anything sideways is a tilted gantry or a shear.
      const Image& b = images[k];
      const double along = (b.proj - images[0].proj) / n_len;
      double side = 0;
      for (int i = 0; i < 3; ++i) {
        const double d = b.pos[i] - images[0].pos[i] - along * n[i] / n_len;
        side += d * d;
      }
      side = std::sqrt(side);
      if (side > 1e-3 * along + kPlaceTol)
        return Status::Error(src->files_[b.file] + ": tilted gantry (or sheared series): the "
                             "slice positions move " + Fmt(side) + " mm sideways over " +
                             Fmt(along) + " mm along the slice normal, so the stack is not "
                             "orthogonal to it (row x column); resample the series first");
    }
    for (size_t k = 1; k < count; ++k) {
      const double g = gaps[k - 1];
      if (std::fabs(g - median) <= tol) continue;
      const double ratio = g / median;
      if (ratio > 1.5 && std::fabs(ratio - std::round(ratio)) < 0.05)
        return Status::Error(folder + ": missing slice: a gap of " + Fmt(g) + " mm between " +
                             src->files_[images[k - 1].file] + " and " +
                             src->files_[images[k].file] + " where the slice spacing is " +
                             Fmt(median) + " mm (about " + std::to_string(int(std::round(ratio)) - 1) +
                             " slice(s) missing)");
    }
    size_t worst = 0;
    double worst_off = 0;
    for (size_t k = 1; k < count; ++k) {
      const double off = std::fabs(images[k].proj - images[0].proj - double(k) * dz_mean);
      if (off > worst_off) { worst_off = off; worst = k; }
    }
    if (worst_off > tol) {
      // Name the gap next to the worst slice that differs most from the median.
      size_t k = worst;
      if (k + 1 < count && std::fabs(gaps[k] - median) > std::fabs(gaps[k - 1] - median)) ++k;
      return Status::Error(folder + ": varying slice spacing: " + Fmt(gaps[k - 1]) +
                           " mm between " + src->files_[images[k - 1].file] + " and " +
                           src->files_[images[k].file] + ", " + Fmt(median) +
                           " mm elsewhere, so " + src->files_[images[worst].file] + " lies " +
                           Fmt(worst_off) + " mm off an even stack (resample the series first)");
    }
    const double dz = (images.back().proj - images.front().proj) / double(count - 1);
    for (int a = 0; a < 3; ++a) step[a] = n[a] * dz;
  }
  if (count > (1u << 20)) return Status::Error(folder + ": too many slices");

  VolumeInfo& info = src->info_;
  info.dims[0] = uint32_t(cols);
  info.dims[1] = uint32_t(rows);
  info.dims[2] = uint32_t(count);
  double* m = info.patient_matrix;
  for (int r = 0; r < 3; ++r) {
    m[r * 4 + 0] = rdir[r] * dx;
    m[r * 4 + 1] = cdir[r] * dy;
    m[r * 4 + 2] = step[r];
    m[r * 4 + 3] = images[0].pos[r];
  }
  m[12] = m[13] = m[14] = 0;
  m[15] = 1;

  // Output type from the rescaled range of the stored bits.
  bool identity = true, integral = true;
  double lo = std::numeric_limits<double>::infinity(), hi = -lo;
  double raw_lo, raw_hi;
  if (stored > 0 && stored < bits) {
    raw_lo = rep ? -std::ldexp(1.0, stored - 1) : 0.0;
    raw_hi = rep ? std::ldexp(1.0, stored - 1) - 1 : std::ldexp(1.0, stored) - 1;
  } else {
    TypeRange(src->in_type_, &raw_lo, &raw_hi);
  }
  for (const Image& im : images) {
    if (im.slope != 1 || im.inter != 0) identity = false;
    if (!IsIntegral(im.slope) || !IsIntegral(im.inter)) integral = false;
    double a = raw_lo * im.slope + im.inter, b = raw_hi * im.slope + im.inter;
    lo = std::min(lo, std::min(a, b));
    hi = std::max(hi, std::max(a, b));
  }
  if (identity) {
    GVX_RETURN_IF_ERROR(ChooseOutputType(src->in_type_, 1, 0, raw_lo, raw_hi, f0, &info.dtype));
  } else if (!integral) {
    info.dtype = DType::kFloat32;
  } else if ((src->in_type_ == InType::kUInt8 || src->in_type_ == InType::kInt8) && lo >= 0 && hi <= 255) {
    info.dtype = DType::kUInt8;
  } else if (lo >= -32768 && hi <= 32767) {
    info.dtype = DType::kInt16;
  } else if (lo >= 0 && hi <= 65535) {
    info.dtype = DType::kUInt16;
  } else if (lo >= -16777216.0 && hi <= 16777216.0) {
    info.dtype = DType::kFloat32;
  } else {
    return Status::Error(f0 + ": unsupported data type: rescaled values span [" + Fmt(lo) + ", " +
                         Fmt(hi) + "], which no store type holds exactly");
  }

  // Descriptors: window, modality, de-identified descriptions. Patient data only with keep_phi.
  const int fi = images[0].file, fr0 = images[0].frame;
  const vtkDICOMValue& wc = md->Get(fi, fr0, DC::WindowCenter);
  const vtkDICOMValue& ww = md->Get(fi, fr0, DC::WindowWidth);
  if (wc.GetNumberOfValues() > 0 && ww.GetNumberOfValues() > 0 && ww.GetDouble(0) > 0) {
    info.has_window = true;
    info.window_center = wc.GetDouble(0);
    info.window_width = ww.GetDouble(0);
  }
  const PatientIdentifiers who = IdentifiersOf(md);
  info.modality = Str(md->Get(0, DC::Modality));
  std::string study = Deidentify(Str(md->Get(0, DC::StudyDescription)), who);
  std::string series = Deidentify(Str(md->Get(0, DC::SeriesDescription)), who);
  info.description = study.empty() ? series : series.empty() ? study : study + " / " + series;
  info.source_format = "dicom";
  src->extra_.push_back({"dicom_series_number", Str(md->Get(0, DC::SeriesNumber))});
  src->extra_.push_back({"dicom_study_description", study});
  src->extra_.push_back({"dicom_series_description", series});
  src->extra_.push_back({"dicom_transfer_syntax", Str(md->Get(0, DC::TransferSyntaxUID))});
  src->extra_.push_back({"dicom_images", std::to_string(count)});
  if (opt.keep_phi) {
    src->extra_.push_back({"patient_name", Str(md->Get(0, DC::PatientName))});
    src->extra_.push_back({"patient_id", Str(md->Get(0, DC::PatientID))});
  }
  *out = std::move(src);
  return Status::Ok();
}

}  // namespace gvx

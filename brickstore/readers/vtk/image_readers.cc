// NIfTI-1/2, NRRD and MetaImage readers: VTK 9.1's readers decode the voxels; the geometry comes
// from the header fields themselves, because VTK 9.1 drops or reshapes it (vtkNIFTIImageReader
// factors spacing out of its matrices and flips slices when qfac = -1; vtkMetaImageReader keeps
// no direction cosines). Axis order: voxel (i, j, k) of the store is voxel (i, j, k) of the file
// (NIfTI dim[1..3], the NRRD/MetaImage axes in file order), i fastest.
//
// Voxels:
//   NRRD: only raw encoding, read by a vtkImageReader set up from the header (data file, byte
//          skip, type, endian), not by vtkNrrdReader, which in 9.1 flips rows for LAS spaces,
//          takes a first axis of at most 9 samples for vector components, refuses any byte skip
//          and reads ASCII data wrongly. ASCII and compressed NRRD are refused.
//   MetaImage: a compressed block must declare CompressedDataSize and is inflated once with
//          zlib before VTK reads it, because MetaIO returns a partial image, without an error,
//          from a truncated or damaged stream.
//
// Geometry:
//   NIfTI: nibabel's rules (get_best_affine): sform when sform_code > 0, else qform when
//          qform_code > 0, else the base affine diag(-dx, dy, dz) centred on the volume. The
//          result maps into RAS; GVX negates its first two rows to get LPS. A pixdim of 0 is
//          1 mm (nibabel and ITK agree); a negative one without an sform is refused (they differ).
//          A quaternion (b, c, d) of length 1 or more is normalised (a 180-degree turn), as in
//          nifti1_io. Metres and microns (xyzt_units) are converted to mm, as ITK converts them.
//   NRRD:  "space directions" (columns, spacing included) and "space origin", converted from the
//          declared space (RAS, LAS, LPS) into LPS; without them, "spacings" on the diagonal
//          and "axis mins" (plus half a spacing on a cell-centred axis) as the origin.
//   MetaImage: ITK's convention: world is LPS; TransformMatrix lists the direction cosine of each
//          voxel axis in turn (three numbers per axis); Offset is the first voxel's position.
// Header values that must be numbers and are not are errors naming the file and the field.
// Not thread-safe (one reader per source).
#include <sys/stat.h>
#include <vtkMetaImageReader.h>
#include <vtkNIFTIImageHeader.h>
#include <vtkNIFTIImageReader.h>
#include <vtk_zlib.h>
#include <vtkImageReader.h>

#include <algorithm>
#include <cerrno>
#include <cmath>
#include <cstdlib>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <limits>
#include <map>
#include <sstream>

#include "brickstore/readers/input.h"
#include "brickstore/readers/vtk/vtk_slab_source.h"

namespace gvx {
namespace {

bool EndsWithCI(std::string s, const std::string& suffix) {
  std::transform(s.begin(), s.end(), s.begin(), ::tolower);
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

int64_t FileSize(const std::string& path) {
  struct stat st;
  if (stat(path.c_str(), &st) != 0) return -1;
  return int64_t(st.st_size);
}

std::string Trim(const std::string& s) {
  size_t a = s.find_first_not_of(" \t\r\n");
  if (a == std::string::npos) return "";
  size_t b = s.find_last_not_of(" \t\r\n");
  return s.substr(a, b - a + 1);
}

std::string Lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(), ::tolower);
  return s;
}

std::string Dirname(const std::string& p) {
  size_t slash = p.find_last_of('/');
  return slash == std::string::npos ? "." : p.substr(0, slash);
}

std::string DimsText(const uint32_t d[3]) {
  return std::to_string(d[0]) + "x" + std::to_string(d[1]) + "x" + std::to_string(d[2]);
}

// Checks a raw (uncompressed) voxel block: `path` must hold exactly offset + need bytes.
Status CheckRawSize(const std::string& path, int64_t offset, int64_t need, const uint32_t d[3],
                    InType t) {
  int64_t size = FileSize(path);
  if (size < 0) return Status::Error(path + ": cannot open the voxel data file");
  // Compared as differences: an offset from a header (NRRD byte skip, MetaImage HeaderSize,
  // NIfTI-2 vox_offset) may be near 2^63, and offset + need overflowed.
  if (offset < 0)
    return Status::Error(path + ": invalid voxel data offset " + std::to_string(offset));
  if (offset > size)
    return Status::Error(path + ": truncated: the voxel data would start at byte " +
                         std::to_string(offset) + ", past the end of the file (" +
                         std::to_string(size) + " bytes)");
  if (size - offset < need)
    return Status::Error(path + ": truncated: the file has " + std::to_string(size) +
                         " bytes but dims " + DimsText(d) + " of " + InTypeName(t) + " need " +
                         std::to_string(offset + need) + " (dims disagree with the file size)");
  if (size - offset > need)
    return Status::Error(path + ": dims " + DimsText(d) + " of " + InTypeName(t) +
                         " disagree with the file size: " + std::to_string(offset + need) +
                         " bytes expected, the file has " + std::to_string(size));
  return Status::Ok();
}

// Three sizes from a header field (NRRD "sizes", MetaImage "DimSize"), each a whole number from
// 1 to 2^20: "4.9" is refused, not read as 4.
Status WholeDims(const std::string& path, const std::string& field, const std::vector<double>& v,
                 uint32_t dims[3]) {
  if (v.size() != 3) return Status::Error(path + ": " + field + " needs 3 numbers");
  for (int i = 0; i < 3; ++i) {
    if (!(v[i] >= 1 && v[i] <= (1 << 20) && v[i] == std::floor(v[i])))
      return Status::Error(path + ": invalid " + field + ": each size must be a whole number from 1 to " +
                           std::to_string(1 << 20));
    dims[i] = uint32_t(v[i]);
  }
  return Status::Ok();
}

// The voxel bytes the dims need, refused past 2^50 (1 PiB), so that the count cannot overflow.
Status VoxelBytes(const std::string& path, const uint32_t d[3], InType t, int64_t* need) {
  const double bytes = double(d[0]) * d[1] * d[2] * InTypeSize(t);
  if (bytes > double(1ull << 50))
    return Status::Error(path + ": dims " + DimsText(d) + " of " + InTypeName(t) +
                         " are larger than any volume GVX reads (over 1 PiB)");
  *need = int64_t(d[0]) * d[1] * d[2] * int64_t(InTypeSize(t));
  return Status::Ok();
}

// ---------------------------------------------------------------- NIfTI
bool NiftiType(int code, InType* t) {
  switch (code) {
    case 2: *t = InType::kUInt8; return true;
    case 4: *t = InType::kInt16; return true;
    case 8: *t = InType::kInt32; return true;
    case 16: *t = InType::kFloat32; return true;
    case 64: *t = InType::kFloat64; return true;
    case 256: *t = InType::kInt8; return true;
    case 512: *t = InType::kUInt16; return true;
    case 768: *t = InType::kUInt32; return true;
    default: return false;
  }
}

// The voxel size pixdim[i] as nibabel and ITK both take it: 0 (unset) means 1 mm.
double NiftiZoom(vtkNIFTIImageHeader* h, int i) {
  const double v = h->GetPixDim(i);
  return v == 0.0 ? 1.0 : v;
}

// The nibabel affine (RAS) of the header, row-major 4x4.
void NiftiAffine(vtkNIFTIImageHeader* h, double a[16]) {
  for (int i = 0; i < 16; ++i) a[i] = (i % 5 == 0) ? 1.0 : 0.0;
  double dx = NiftiZoom(h, 1), dy = NiftiZoom(h, 2), dz = NiftiZoom(h, 3);
  if (h->GetSFormCode() > 0) {
    double r[3][4];
    h->GetSRowX(r[0]);
    h->GetSRowY(r[1]);
    h->GetSRowZ(r[2]);
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 4; ++j) a[i * 4 + j] = r[i][j];
  } else if (h->GetQFormCode() > 0) {
    double b = h->GetQuaternB(), c = h->GetQuaternC(), d = h->GetQuaternD();
    double w2 = 1.0 - (b * b + c * c + d * d);
    double w = w2 > 0 ? std::sqrt(w2) : 0.0;
    if (w2 < 1e-7) {
      // (b, c, d) of length 1 or more: a 180-degree turn about that axis. The matrix below is
      // quadratic in b, c, d, so an axis longer than 1 would scale every voxel axis by its
      // squared length; it is normalised first, as nifti1_io (and so ITK) does.
      const double len = std::sqrt(b * b + c * c + d * d);
      b /= len;
      c /= len;
      d /= len;
      w = 0.0;
    }
    double R[3][3] = {{w * w + b * b - c * c - d * d, 2 * (b * c - w * d), 2 * (b * d + w * c)},
                      {2 * (b * c + w * d), w * w + c * c - b * b - d * d, 2 * (c * d - w * b)},
                      {2 * (b * d - w * c), 2 * (c * d + w * b), w * w + d * d - c * c - b * b}};
    double qfac = h->GetPixDim(0) < 0 ? -1.0 : 1.0;
    double z[3] = {dx, dy, dz * qfac};
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) a[i * 4 + j] = R[i][j] * z[j];
    a[3] = h->GetQOffsetX();
    a[7] = h->GetQOffsetY();
    a[11] = h->GetQOffsetZ();
  } else {
    double z[3] = {-dx, dy, dz};
    for (int i = 0; i < 3; ++i) {
      double n = i == 0 ? double(h->GetDim(1)) : i == 1 ? double(h->GetDim(2)) : double(h->GetDim(3));
      if (n < 1) n = 1;
      a[i * 5] = z[i];
      a[i * 4 + 3] = -(n - 1) / 2.0 * z[i];
    }
  }
}

// ---------------------------------------------------------------- NRRD / MetaImage headers
// Reads "key<sep>value" header lines. NRRD: until the blank line; MetaImage: until
// ElementDataFile. *data_offset is the byte offset right after the header.
Status ReadKeyValues(const std::string& path, bool nrrd, std::map<std::string, std::string>* kv,
                     int64_t* data_offset) {
  std::ifstream f(path, std::ios::binary);
  if (!f) return Status::Error(path + ": cannot open");
  std::string line;
  int64_t pos = 0;
  bool first = true;
  for (int number = 1; std::getline(f, line); ++number) {
    pos += int64_t(line.size()) + 1;
    if (!f.eof() && line.size() > 4096) return Status::Error(path + ": header line too long");
    // A NUL ends a C string: a file name (or a message) holding one was cut short at it, and
    // "data file: v<NUL>.raw" read the file v.
    if (line.find('\0') != std::string::npos)
      return Status::Error(path + ": header line " + std::to_string(number) +
                           " holds a NUL byte (a damaged header?)");
    std::string t = Trim(line);
    if (nrrd && first) {
      first = false;
      if (t.rfind("NRRD", 0) != 0) return Status::Error(path + ": not a NRRD file (no NRRD magic)");
      continue;
    }
    if (nrrd && t.empty()) break;
    if (nrrd && t[0] == '#') continue;
    size_t sep = nrrd ? t.find(':') : t.find('=');
    if (sep == std::string::npos) {
      if (nrrd) return Status::Error(path + ": malformed NRRD header line '" + t + "'");
      continue;
    }
    std::string key = Trim(t.substr(0, sep)), value = Trim(t.substr(sep + 1));
    if (nrrd && !value.empty() && value[0] == '=') value = Trim(value.substr(1));  // key:=value
    (*kv)[nrrd ? Lower(key) : key] = value;
    if (!nrrd && key == "ElementDataFile") break;
  }
  *data_offset = pos;
  return Status::Ok();
}

// The detached data file a NRRD header names ("data file", else "datafile"), as written; ""
// where the voxels follow the header in its own file.
std::string NrrdDataFile(std::map<std::string, std::string>& kv) {
  return kv.count("data file") ? kv["data file"] : kv.count("datafile") ? kv["datafile"] : "";
}

// A data file that `header` names, as its reader opens it: relative to the header's folder.
std::string BesideHeader(const std::string& header, const std::string& name) {
  return name[0] == '/' ? name : Dirname(header) + "/" + name;
}

// A MetaImage boolean field as MetaIO reads it: true when the value starts with T, t or 1
// ("True", "T", "1"), false otherwise (and when absent).
bool MetaBool(std::map<std::string, std::string>& kv, const std::string& key) {
  const std::string v = kv.count(key) ? kv[key] : "";
  return !v.empty() && (v[0] == 'T' || v[0] == 't' || v[0] == '1');
}

std::vector<double> Numbers(const std::string& s) {
  std::vector<double> v;
  std::string t = s;
  for (char& c : t)
    if (c == '(' || c == ')' || c == ',') c = ' ';
  std::istringstream is(t);
  double x;
  while (is >> x) v.push_back(x);
  return v;
}

// Parses a header value that must be one integer; errors name the file and the field.
Status ParseInt(const std::string& path, const std::string& field, const std::string& text,
                int64_t* out) {
  const std::string t = Trim(text);
  char* end = nullptr;
  errno = 0;
  const long long v = t.empty() ? 0 : std::strtoll(t.c_str(), &end, 10);
  if (t.empty() || *end != '\0' || errno == ERANGE)
    return Status::Error(path + ": header field \"" + field + "\" must be an integer, not '" + t +
                         "'");
  *out = int64_t(v);
  return Status::Ok();
}

// The VTK scalar type that holds InType t.
int VtkTypeOf(InType t) {
  switch (t) {
    case InType::kInt8: return VTK_SIGNED_CHAR;
    case InType::kUInt8: return VTK_UNSIGNED_CHAR;
    case InType::kInt16: return VTK_SHORT;
    case InType::kUInt16: return VTK_UNSIGNED_SHORT;
    case InType::kInt32: return VTK_INT;
    case InType::kUInt32: return VTK_UNSIGNED_INT;
    case InType::kFloat32: return VTK_FLOAT;
    case InType::kFloat64: return VTK_DOUBLE;
  }
  return VTK_VOID;
}

// Inflates the zlib (or gzip) stream in `path` from `offset` (`limit` bytes, or to the end when
// negative), keeping nothing, to prove that it is complete and holds exactly `need` bytes: VTK
// 9.1's MetaImage reader decodes a truncated or damaged stream without reporting an error. With
// `members`, gzip members that follow the first are inflated too (a .nii.gz written by
// concatenating gzip files, or bgzip's blocks, as zlib's gzread reads them); bytes after the last
// member that do not start another are ignored, as gzread ignores them.
Status CheckZlibStream(const std::string& path, int64_t offset, int64_t limit, int64_t need,
                       const uint32_t d[3], InType t, bool members = false) {
  std::FILE* f = std::fopen(path.c_str(), "rb");
  if (!f) return Status::Error(path + ": cannot open the voxel data file");
  if (fseeko(f, off_t(offset), SEEK_SET) != 0) {
    std::fclose(f);
    return Status::Error(path + ": truncated: no compressed data after the header");
  }
  z_stream z;
  std::memset(&z, 0, sizeof z);
  inflateInit2(&z, 15 + 32);  // zlib or gzip header, as MetaIO accepts
  std::vector<unsigned char> in(1 << 18), sink(1 << 20);
  int64_t total = 0, left = limit < 0 ? std::numeric_limits<int64_t>::max() : limit;
  int ret = Z_OK;
  for (;;) {
    if (z.avail_in == 0) {
      if (left <= 0) break;
      const size_t n = std::fread(in.data(), 1, size_t(std::min<int64_t>(left, in.size())), f);
      if (n == 0) break;
      left -= int64_t(n);
      z.next_in = in.data();
      z.avail_in = uInt(n);
    }
    if (ret == Z_STREAM_END) {  // a member ended and input follows
      if (!members || z.next_in[0] != 0x1f) break;  // not the first byte of a gzip header
      inflateReset(&z);
    }
    do {
      z.next_out = sink.data();
      z.avail_out = uInt(sink.size());
      ret = inflate(&z, Z_NO_FLUSH);
      total += int64_t(sink.size() - z.avail_out);
    } while (ret == Z_OK && z.avail_out == 0);
    if (ret != Z_OK && ret != Z_STREAM_END && ret != Z_BUF_ERROR) break;
    if (ret == Z_STREAM_END && !members) break;
  }
  inflateEnd(&z);
  std::fclose(f);
  if (ret != Z_STREAM_END && ret != Z_OK && ret != Z_BUF_ERROR)
    return Status::Error(path + ": damaged compressed voxel data (zlib: " +
                         (z.msg ? std::string(z.msg) : std::to_string(ret)) + ")");
  if (ret != Z_STREAM_END)
    return Status::Error(path + ": truncated: the compressed voxel data end after " +
                         std::to_string(total) + " of " + std::to_string(need) + " bytes (dims " +
                         DimsText(d) + " of " + InTypeName(t) + ")");
  if (total != need)
    return Status::Error(path + ": dims " + DimsText(d) + " of " + InTypeName(t) +
                         " disagree with the compressed data: " + std::to_string(need) +
                         " bytes expected, the stream holds " + std::to_string(total));
  return Status::Ok();
}

Status OpenVtkImage(VtkVolumeSetup* s, vtkImageAlgorithm* reader) {
  s->catcher = vtkSmartPointer<VtkErrorCatcher>::New();
  s->catcher->Watch(reader);
  s->reader = reader;
  reader->UpdateInformation();
  if (s->catcher->failed() || reader->GetErrorCode() != 0)
    return Status::Error(s->path + ": cannot read the header: " + s->catcher->errors);
  return Status::Ok();
}

// A raw voxel block of `s->info.dims` and `s->in_type` at byte `offset` of `data`, read by
// vtkImageReader slab by slab (out-of-core), rows in file order.
Status OpenRawBlock(VtkVolumeSetup* s, const std::string& data, int64_t offset, bool big_endian) {
  auto reader = vtkSmartPointer<vtkImageReader>::New();
  reader->SetFileName(data.c_str());
  reader->SetFileDimensionality(3);
  reader->SetDataExtent(0, int(s->info.dims[0]) - 1, 0, int(s->info.dims[1]) - 1, 0,
                        int(s->info.dims[2]) - 1);
  reader->SetDataScalarType(VtkTypeOf(s->in_type));
  reader->SetNumberOfScalarComponents(1);
  reader->SetHeaderSize(static_cast<unsigned long>(offset));
  reader->SetFileLowerLeft(1);
  if (big_endian) reader->SetDataByteOrderToBigEndian();
  else reader->SetDataByteOrderToLittleEndian();
  return OpenVtkImage(s, reader);
}

}  // namespace

// The start of a NIfTI file (inflated where it is a .nii.gz: gzread reads a plain file as it
// is) must be a NIfTI-1 or NIfTI-2 header: sizeof_hdr 348 with the magic "n+1" at byte 344, or
// 540 with "n+2\0\r\n\032\n" at byte 4, in either byte order. vtkNIFTIImageReader takes a
// header without them for Analyze 7.5, and a damaged one then crashed it (SIGBUS) before any
// check of GVX's.
Status CheckNiftiHeader(const std::string& path) {
  gzFile g = gzopen(path.c_str(), "rb");
  if (!g) return Status::Error(path + ": cannot open: " + std::strerror(errno));
  unsigned char b[544] = {};
  const int n = gzread(g, b, sizeof b);
  gzclose(g);
  auto size_is = [&](uint32_t want) {
    const uint32_t le = uint32_t(b[0]) | uint32_t(b[1]) << 8 | uint32_t(b[2]) << 16 | uint32_t(b[3]) << 24;
    const uint32_t be = uint32_t(b[3]) | uint32_t(b[2]) << 8 | uint32_t(b[1]) << 16 | uint32_t(b[0]) << 24;
    return le == want || be == want;
  };
  const bool nifti1 = n >= 348 && size_is(348) && std::memcmp(b + 344, "n+1", 4) == 0;
  const bool nifti2 = n >= 540 && size_is(540) && std::memcmp(b + 4, "n+2\0\r\n\032\n", 8) == 0;
  if (!nifti1 && !nifti2)
    return Status::Error(path + ": not a NIfTI-1 or NIfTI-2 file (no NIfTI header size and "
                         "magic at its start; Analyze 7.5 headers are not read)");
  return Status::Ok();
}

Status OpenNifti(const std::string& path, const InputOptions& opt, std::unique_ptr<SlabSource>* out) {
  GVX_RETURN_IF_ERROR(CheckNiftiHeader(path));
  auto reader = vtkSmartPointer<vtkNIFTIImageReader>::New();
  if (!reader->CanReadFile(path.c_str()))
    return Status::Error(path + ": not a readable NIfTI-1/NIfTI-2 file (bad or truncated header)");
  reader->SetFileName(path.c_str());
  VtkVolumeSetup s;
  s.path = path;
  GVX_RETURN_IF_ERROR(OpenVtkImage(&s, reader));
  vtkNIFTIImageHeader* h = reader->GetNIFTIHeader();
  const int64_t ndim = h->GetDim(0);
  if (ndim < 1 || ndim > 7) return Status::Error(path + ": invalid NIfTI dim[0] = " + std::to_string(ndim));
  int64_t d[8];
  for (int i = 1; i <= 7; ++i) d[i] = i <= ndim ? h->GetDim(i) : 1;
  for (int i = 1; i <= 7; ++i)
    if (d[i] < 1) return Status::Error(path + ": invalid NIfTI dimension dim[" + std::to_string(i) + "]");
  for (int i = 4; i <= 7; ++i)
    if (d[i] > 1)
      return Status::Error(path + ": unsupported: a " + std::to_string(ndim) +
                           "-D NIfTI (dim[" + std::to_string(i) + "] = " + std::to_string(d[i]) +
                           "); only 3-D scalar volumes are supported");
  for (int i = 1; i <= 3; ++i)
    if (d[i] > (1 << 20)) return Status::Error(path + ": NIfTI dimension too large");
  if (!NiftiType(h->GetDataType(), &s.in_type))
    return Status::Error(path + ": unsupported data type: NIfTI datatype code " +
                         std::to_string(h->GetDataType()) +
                         " (supported: uint8, int8, int16, uint16, int32, uint32, float32, float64)");
  s.info.dims[0] = uint32_t(d[1]);
  s.info.dims[1] = uint32_t(d[2]);
  s.info.dims[2] = uint32_t(d[3]);
  int64_t need = 0;
  GVX_RETURN_IF_ERROR(VoxelBytes(path, s.info.dims, s.in_type, &need));
  // The voxels of a .nii follow the header and its 4 extension bytes. An offset inside the header
  // read the header's own bytes as voxels; a negative one, bytes before the file's start.
  const std::string magic = h->GetMagic();
  const bool nifti2 = magic.rfind("n+2", 0) == 0 || magic.rfind("ni2", 0) == 0;
  const int64_t vox_offset = h->GetVoxOffset(), header_end = nifti2 ? 544 : 352;
  if (vox_offset < header_end)
    return Status::Error(path + ": vox_offset " + std::to_string(vox_offset) +
                         " lies inside the header (the voxels start at byte " +
                         std::to_string(header_end) + " or later)");
  s.read_whole = EndsWithCI(path, ".gz");
  if (!s.read_whole) {
    // An uncompressed .nii: voxels from vox_offset to the end, exactly.
    GVX_RETURN_IF_ERROR(CheckRawSize(path, vox_offset, need, s.info.dims, s.in_type));
  } else {
    if (vox_offset > std::numeric_limits<int64_t>::max() - need)  // offset + need overflows
      return Status::Error(path + ": truncated: vox_offset " + std::to_string(vox_offset) +
                           " is past the end of any file");
    // .nii.gz: gzip streams cannot seek backwards cheaply, so the whole image is decoded once at
    // open (not out-of-core). The stream is inflated once first, keeping nothing, so that a
    // truncated or damaged file, or one whose header claims more voxels than it holds, is
    // refused before the image's memory is asked for.
    GVX_RETURN_IF_ERROR(CheckZlibStream(path, 0, -1, vox_offset + need,
                                        s.info.dims, s.in_type, /*members=*/true));
  }
  s.flip_z = reader->GetQFac() < 0;
  // VTK 9.1's NIfTI reader returns wrong voxels for sub-extents when it flips slices (qfac = -1):
  // such files are decoded whole at open (not out-of-core).
  if (s.flip_z) s.read_whole = true;
  // Without an sform the voxel sizes build the matrix; nibabel takes a negative one's absolute
  // value and ITK keeps its sign (a flip), so such a file is refused rather than guessed.
  if (h->GetSFormCode() <= 0)
    for (int i = 1; i <= 3; ++i)
      if (h->GetPixDim(i) < 0)
        return Status::Error(path + ": ambiguous geometry: pixdim[" + std::to_string(i) +
                             "] is negative (readers disagree on whether it flips the axis)");
  double a[16];
  NiftiAffine(h, a);
  // The affine is in the file's spatial unit (xyzt_units bits 0-2: 1 metre, 2 mm, 3 micron;
  // 0, unknown, is taken as mm). The store is in mm, so metres and microns are converted, as
  // ITK converts them; taken as mm they made the volume 1000 times too small or too large.
  const int space_unit = h->GetXYZTUnits() & 0x07;
  const double to_mm = space_unit == 1 ? 1000.0 : space_unit == 3 ? 0.001 : 1.0;
  for (int c = 0; c < 4; ++c) {
    a[0 * 4 + c] = -a[0 * 4 + c] * to_mm;
    a[1 * 4 + c] = -a[1 * 4 + c] * to_mm;
    a[2 * 4 + c] *= to_mm;
  }
  std::copy(a, a + 16, s.info.patient_matrix);
  double slope = h->GetSclSlope(), inter = h->GetSclInter();
  if (!std::isfinite(slope) || slope == 0.0) { slope = 1.0; inter = 0.0; }
  if (!std::isfinite(inter)) inter = 0.0;
  s.slope = slope;
  s.inter = inter;
  if (h->GetCalMax() > h->GetCalMin()) {
    s.info.has_window = true;
    s.info.window_center = 0.5 * (h->GetCalMax() + h->GetCalMin());
    s.info.window_width = h->GetCalMax() - h->GetCalMin();
  }
  s.info.source_format = nifti2 ? "nifti2" : "nifti1";
  // descrip is free text that may carry identifiers: it is not copied.
  return VtkVolumeSource::Open(std::move(s), out);
}

std::string DetachedDataFile(const std::string& header, bool nrrd) {
  std::map<std::string, std::string> kv;
  int64_t offset = 0;
  if (!ReadKeyValues(header, nrrd, &kv, &offset).ok()) return "";
  std::string df = nrrd ? NrrdDataFile(kv) : kv["ElementDataFile"];
  if (!nrrd && Lower(df) == "local") df.clear();
  return df.empty() ? "" : BesideHeader(header, df);
}

Status OpenNrrd(const std::string& path, const InputOptions& opt, std::unique_ptr<SlabSource>* out) {
  std::map<std::string, std::string> kv;
  int64_t offset = 0;
  GVX_RETURN_IF_ERROR(ReadKeyValues(path, true, &kv, &offset));
  VtkVolumeSetup s;
  s.path = path;
  int64_t dimension = 0;
  if (kv.count("dimension") == 0) return Status::Error(path + ": NRRD \"dimension\" is missing");
  GVX_RETURN_IF_ERROR(ParseInt(path, "dimension", kv["dimension"], &dimension));
  if (dimension != 3)
    return Status::Error(path + ": unsupported: NRRD dimension must be 3 (a scalar volume)");
  GVX_RETURN_IF_ERROR(WholeDims(path, "NRRD \"sizes\"", Numbers(kv["sizes"]), s.info.dims));
  std::string type = Lower(kv["type"]);
  static const std::map<std::string, InType> kTypes = {
      {"signed char", InType::kInt8}, {"int8", InType::kInt8}, {"int8_t", InType::kInt8},
      {"uchar", InType::kUInt8}, {"unsigned char", InType::kUInt8}, {"uint8", InType::kUInt8},
      {"uint8_t", InType::kUInt8}, {"short", InType::kInt16}, {"short int", InType::kInt16},
      {"signed short", InType::kInt16}, {"signed short int", InType::kInt16},
      {"int16", InType::kInt16}, {"int16_t", InType::kInt16}, {"ushort", InType::kUInt16},
      {"unsigned short", InType::kUInt16}, {"unsigned short int", InType::kUInt16},
      {"uint16", InType::kUInt16}, {"uint16_t", InType::kUInt16}, {"int", InType::kInt32},
      {"signed int", InType::kInt32}, {"int32", InType::kInt32}, {"int32_t", InType::kInt32},
      {"uint", InType::kUInt32}, {"unsigned int", InType::kUInt32}, {"uint32", InType::kUInt32},
      {"uint32_t", InType::kUInt32}, {"float", InType::kFloat32}, {"double", InType::kFloat64}};
  auto it = kTypes.find(type);
  if (it == kTypes.end())
    return Status::Error(path + ": unsupported data type: NRRD type '" + kv["type"] + "'");
  s.in_type = it->second;
  std::string enc = Lower(kv["encoding"]);
  if (enc == "ascii" || enc == "text" || enc == "txt")
    return Status::Error(path + ": ASCII NRRD is not supported (encoding: " + kv["encoding"] +
                         "); convert it to raw encoding");
  if (enc != "raw")
    return Status::Error(path + ": unsupported NRRD encoding '" + kv["encoding"] +
                         "' (only raw is read); convert it to raw encoding");
  // Every axis must be a spatial sample axis: a vector or colour axis is not a scalar volume.
  if (kv.count("kinds")) {
    std::istringstream is(kv["kinds"]);
    std::string kind;
    while (is >> kind) {
      const std::string k = Lower(kind);
      if (k != "domain" && k != "space" && k != "time" && k != "???" && k != "none")
        return Status::Error(path + ": unsupported data type: NRRD axis kind '" + kind +
                             "' (only scalar volumes, whose axes are all domain or space)");
    }
  }
  for (const char* k : {"line skip", "lineskip"}) {
    int64_t lines = 0;
    if (kv.count(k)) GVX_RETURN_IF_ERROR(ParseInt(path, k, kv[k], &lines));
    if (lines != 0) return Status::Error(path + ": unsupported: NRRD \"line skip\"");
  }
  bool big_endian = false;
  if (kv.count("endian")) {
    const std::string e = Lower(kv["endian"]);
    if (e != "little" && e != "big")
      return Status::Error(path + ": NRRD \"endian\" must be little or big, not '" +
                           kv["endian"] + "'");
    big_endian = e == "big";
  } else if (InTypeSize(s.in_type) > 1) {
    return Status::Error(path + ": NRRD \"endian\" is missing (needed for " +
                         InTypeName(s.in_type) + " data)");
  }
  // Geometry into LPS.
  double m[16] = {1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1};
  if (kv.count("space directions")) {
    std::string sd = kv["space directions"];
    if (Lower(sd).find("none") != std::string::npos)
      return Status::Error(path + ": unsupported: a non-spatial NRRD axis ('none' direction)");
    std::vector<double> v = Numbers(sd);
    if (v.size() != 9) return Status::Error(path + ": NRRD \"space directions\" needs 3 vectors of 3");
    for (int axis = 0; axis < 3; ++axis)
      for (int r = 0; r < 3; ++r) m[r * 4 + axis] = v[axis * 3 + r];
    if (kv.count("space origin")) {
      std::vector<double> o = Numbers(kv["space origin"]);
      if (o.size() != 3) return Status::Error(path + ": NRRD \"space origin\" needs 3 numbers");
      for (int r = 0; r < 3; ++r) m[r * 4 + 3] = o[r];
    }
    std::string space = Lower(kv.count("space") ? kv["space"] : "left-posterior-superior");
    double flip[3] = {1, 1, 1};
    if (space == "right-anterior-superior" || space == "ras") flip[0] = flip[1] = -1;
    else if (space == "left-anterior-superior" || space == "las") flip[1] = -1;
    else if (space != "left-posterior-superior" && space != "lps")
      return Status::Error(path + ": unsupported NRRD space '" + kv["space"] +
                           "' (use RAS, LAS or LPS)");
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 4; ++c) m[r * 4 + c] *= flip[r];
  } else if (kv.count("spacings")) {
    std::vector<double> sp = Numbers(kv["spacings"]);
    if (sp.size() != 3) return Status::Error(path + ": NRRD \"spacings\" needs 3 numbers");
    for (int i = 0; i < 3; ++i) m[i * 5] = sp[i];
    // "axis mins" places the first sample, as teem's nrrdOriginCalculate (and so ITK) reads it:
    // at the min on a node-centred axis, half a spacing past it on a cell-centred one (the
    // default when "centers" is absent or unknown).
    if (kv.count("axis mins")) {
      std::vector<double> lo = Numbers(kv["axis mins"]);
      if (lo.size() != 3) return Status::Error(path + ": NRRD \"axis mins\" needs 3 numbers");
      std::vector<std::string> centers;
      std::istringstream is(kv.count("centers") ? kv["centers"] : kv["centerings"]);
      for (std::string c; is >> c;) centers.push_back(Lower(c));
      for (int i = 0; i < 3; ++i) {
        const bool node = size_t(i) < centers.size() && centers[i] == "node";
        m[i * 4 + 3] = lo[i] + (node ? 0.0 : 0.5 * sp[i]);
      }
    }
  }
  std::copy(m, m + 16, s.info.patient_matrix);
  std::string data = path;
  int64_t off = offset;
  const std::string df = NrrdDataFile(kv);
  if (!df.empty()) {
    if (df.find(' ') != std::string::npos || Lower(df).rfind("list", 0) == 0)
      return Status::Error(path + ": unsupported: multi-file NRRD data");
    data = BesideHeader(path, df);
    off = 0;
  }
  int64_t skip = 0;
  for (const char* k : {"byte skip", "byteskip"})
    if (kv.count(k)) GVX_RETURN_IF_ERROR(ParseInt(path, k, kv[k], &skip));
  int64_t need = 0;
  GVX_RETURN_IF_ERROR(VoxelBytes(path, s.info.dims, s.in_type, &need));
  if (skip == -1) {  // the NRRD rule: the voxels are the last `need` bytes of the data file
    const int64_t size = FileSize(data);
    if (size < 0) return Status::Error(data + ": cannot open the voxel data file");
    if (size < off + need)
      return Status::Error(data + ": truncated: dims " + DimsText(s.info.dims) + " need " +
                           std::to_string(need) + " bytes, the file has " + std::to_string(size));
    off = size - need;
  } else if (skip < 0) {
    return Status::Error(path + ": NRRD \"byte skip\" must be -1 or a byte count, not " +
                         std::to_string(skip));
  } else {
    if (__builtin_add_overflow(off, skip, &off))  // CheckRawSize names a skip past the end
      off = std::numeric_limits<int64_t>::max();
    GVX_RETURN_IF_ERROR(CheckRawSize(data, off, need, s.info.dims, s.in_type));
  }
  // The voxels are a plain raw block. (VTK 9.1's vtkNrrdReader would flip rows for LAS spaces,
  // take a first axis of at most 9 samples as vector components, and refuse any byte skip.)
  GVX_RETURN_IF_ERROR(OpenRawBlock(&s, data, off, big_endian));
  s.info.source_format = "nrrd";
  return VtkVolumeSource::Open(std::move(s), out);
}

Status OpenMetaImage(const std::string& path, const InputOptions& opt,
                     std::unique_ptr<SlabSource>* out) {
  std::map<std::string, std::string> kv;
  int64_t offset = 0;
  GVX_RETURN_IF_ERROR(ReadKeyValues(path, false, &kv, &offset));
  VtkVolumeSetup s;
  s.path = path;
  if (kv.count("NDims") == 0 || kv.count("DimSize") == 0 || kv.count("ElementDataFile") == 0)
    return Status::Error(path + ": not a MetaImage header (NDims, DimSize, ElementDataFile needed)");
  int64_t ndims = 0;
  GVX_RETURN_IF_ERROR(ParseInt(path, "NDims", kv["NDims"], &ndims));
  if (ndims != 3) return Status::Error(path + ": unsupported: MetaImage NDims must be 3");
  GVX_RETURN_IF_ERROR(WholeDims(path, "MetaImage DimSize", Numbers(kv["DimSize"]), s.info.dims));
  int64_t channels = 1;
  if (kv.count("ElementNumberOfChannels"))
    GVX_RETURN_IF_ERROR(
        ParseInt(path, "ElementNumberOfChannels", kv["ElementNumberOfChannels"], &channels));
  if (channels != 1)
    return Status::Error(path + ": unsupported data type: " + std::to_string(channels) +
                         " channels per voxel (only scalar volumes)");
  static const std::map<std::string, InType> kTypes = {
      {"MET_CHAR", InType::kInt8}, {"MET_UCHAR", InType::kUInt8}, {"MET_SHORT", InType::kInt16},
      {"MET_USHORT", InType::kUInt16}, {"MET_INT", InType::kInt32}, {"MET_UINT", InType::kUInt32},
      {"MET_LONG", InType::kInt32}, {"MET_ULONG", InType::kUInt32},
      {"MET_FLOAT", InType::kFloat32}, {"MET_DOUBLE", InType::kFloat64}};
  auto it = kTypes.find(kv["ElementType"]);
  if (it == kTypes.end())
    return Status::Error(path + ": unsupported data type: MetaImage ElementType '" +
                         kv["ElementType"] + "'");
  s.in_type = it->second;
  double spacing[3] = {1, 1, 1}, origin[3] = {0, 0, 0}, dir[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
  std::string sp_key = kv.count("ElementSpacing") ? "ElementSpacing" : "ElementSize";
  if (kv.count(sp_key)) {
    std::vector<double> v = Numbers(kv[sp_key]);
    if (v.size() != 3) return Status::Error(path + ": MetaImage " + sp_key + " needs 3 numbers");
    std::copy(v.begin(), v.end(), spacing);
  }
  // MetaIO reads the three synonyms in turn, the later overwriting: Origin wins, then Offset.
  for (const char* k : {"Origin", "Offset", "Position"}) {
    if (kv.count(k)) {
      std::vector<double> v = Numbers(kv[k]);
      if (v.size() != 3) return Status::Error(path + ": MetaImage " + k + " needs 3 numbers");
      std::copy(v.begin(), v.end(), origin);
      break;
    }
  }
  for (const char* k : {"TransformMatrix", "Rotation", "Orientation"}) {
    if (kv.count(k)) {
      std::vector<double> v = Numbers(kv[k]);
      if (v.size() != 9) return Status::Error(path + ": MetaImage " + k + " needs 9 numbers");
      // v[3*axis + r] is component r of voxel axis `axis`; SetGeometry wants columns = axes.
      for (int axis = 0; axis < 3; ++axis)
        for (int r = 0; r < 3; ++r) dir[r * 3 + axis] = v[axis * 3 + r];
      break;
    }
  }
  s.info.SetGeometry(spacing, origin, dir);
  // BinaryData = False: the voxels are text, which would pass for raw bytes of the same length.
  if (kv.count("BinaryData") && !MetaBool(kv, "BinaryData"))
    return Status::Error(path + ": ASCII MetaImage is not supported (BinaryData = " +
                         kv["BinaryData"] + "); convert it to binary data");
  const bool compressed = MetaBool(kv, "CompressedData");
  const std::string edf = kv["ElementDataFile"];
  const bool local = Lower(edf) == "local";
  int64_t need = 0;
  GVX_RETURN_IF_ERROR(VoxelBytes(path, s.info.dims, s.in_type, &need));
  bool has_header_size = kv.count("HeaderSize") > 0;
  int64_t header_size = 0;
  if (has_header_size) GVX_RETURN_IF_ERROR(ParseInt(path, "HeaderSize", kv["HeaderSize"], &header_size));
  std::string data = path;
  int64_t data_offset = offset;
  if (local) {
    // MetaIO would seek to byte HeaderSize of the header file itself, into the header's text.
    if (has_header_size && header_size != 0 && header_size != offset)
      return Status::Error(path + ": HeaderSize = " + std::to_string(header_size) +
                           " with ElementDataFile = LOCAL: the voxels follow the header, at byte " +
                           std::to_string(offset));
  } else {
    if (edf.find(' ') != std::string::npos || Lower(edf) == "list")
      return Status::Error(path + ": unsupported: multi-file MetaImage data");
    data = BesideHeader(path, edf);
    data_offset = header_size;
    if (header_size == -1) {  // MetaIO's rule: the voxels are the last bytes of the data file
      if (compressed)
        return Status::Error(path + ": HeaderSize = -1 with compressed data: the stream's start is unknown");
      const int64_t size = FileSize(data);
      if (size < 0) return Status::Error(data + ": cannot open the voxel data file");
      if (size < need)
        return Status::Error(data + ": truncated: dims " + DimsText(s.info.dims) + " of " +
                             InTypeName(s.in_type) + " need " + std::to_string(need) +
                             " bytes, the file has " + std::to_string(size));
      data_offset = size - need;
    } else if (header_size < 0) {
      return Status::Error(path + ": MetaImage HeaderSize must be -1 or a byte count, not " +
                           std::to_string(header_size));
    }
  }
  s.info.source_format = "metaimage";
  if (kv.count("Modality")) {
    std::string mod = kv["Modality"];
    if (mod.rfind("MET_MOD_", 0) == 0) mod = mod.substr(8);
    if (mod != "UNKNOWN") s.info.modality = mod;
  }
  if (!compressed) {
    // A plain raw block: read slab by slab (out-of-core) at exactly the offset checked here.
    GVX_RETURN_IF_ERROR(CheckRawSize(data, data_offset, need, s.info.dims, s.in_type));
    // MetaIO takes BinaryDataByteOrderMSB over its synonym ElementByteOrderMSB.
    const bool big_endian = MetaBool(kv, kv.count("BinaryDataByteOrderMSB")
                                             ? "BinaryDataByteOrderMSB" : "ElementByteOrderMSB");
    GVX_RETURN_IF_ERROR(OpenRawBlock(&s, data, data_offset, big_endian));
    return VtkVolumeSource::Open(std::move(s), out);
  }
  // VTK's MetaImage reader, which decodes the compressed data, types MET_LONG and MET_ULONG as
  // the 8-byte C long on this platform, while MetaIO stores 4 bytes.
  if (kv["ElementType"] == "MET_LONG" || kv["ElementType"] == "MET_ULONG")
    return Status::Error(path + ": unsupported: compressed " + kv["ElementType"] +
                         " data (store it uncompressed, or as MET_INT / MET_UINT)");
  // MetaIO (in VTK and ITK alike) misreads a compressed block whose size is not declared.
  if (!kv.count("CompressedDataSize"))
    return Status::Error(path + ": unsupported: compressed MetaImage without CompressedDataSize");
  int64_t packed = 0;
  GVX_RETURN_IF_ERROR(ParseInt(path, "CompressedDataSize", kv["CompressedDataSize"], &packed));
  const int64_t size = FileSize(data);
  if (size < 0) return Status::Error(data + ": cannot open the voxel data file");
  if (packed <= 0 || size - data_offset < packed)
    return Status::Error(data + ": truncated: CompressedDataSize is " + std::to_string(packed) +
                         " bytes, " + std::to_string(std::max<int64_t>(0, size - data_offset)) +
                         " follow the header");
  GVX_RETURN_IF_ERROR(CheckZlibStream(data, data_offset, packed, need, s.info.dims, s.in_type));
  // Compressed MetaImage data is one zlib stream, and VTK 9.1's MetaImage reader crashes on
  // repeated sub-extent updates: it is decoded whole at open (not out-of-core).
  s.read_whole = true;
  auto reader = vtkSmartPointer<vtkMetaImageReader>::New();
  reader->SetFileName(path.c_str());
  GVX_RETURN_IF_ERROR(OpenVtkImage(&s, reader));
  return VtkVolumeSource::Open(std::move(s), out);
}

}  // namespace gvx

// MetadataNotes: the "notes" of a store's metadata JSON (what its reader assumed where the input
// did not say, e.g. "no PixelSpacing: 1 mm pixels assumed"), bounded, for whatever shows the
// store's images: the render node's OpenSession/RenderImage answers and gvx-snap's stderr.
// Needs nlohmann_json, which the dependency-free core does not have: the library is built only
// where it is found, and gvx-snap is built without it (GVX_HAVE_METADATA_NOTES undefined) where
// not. Pure functions of their argument; any thread.
#pragma once

#include <cstddef>
#include <string>
#include <vector>

namespace gvx {

// At most kMaxNotes, each cut to kMaxNoteBytes at a UTF-8 boundary; none where the JSON has none
// (or is not an object, or its "notes" is not an array); entries that are not strings are
// skipped.
constexpr size_t kMaxNotes = 8, kMaxNoteBytes = 256;
std::vector<std::string> MetadataNotes(const std::string& metadata_json);

// `notes` as one JSON array of strings (for a tool's JSON output), with any invalid UTF-8
// replaced rather than thrown on.
std::string NotesJsonArray(const std::vector<std::string>& notes);

}  // namespace gvx

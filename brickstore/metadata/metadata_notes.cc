// MetadataNotes implementation (nlohmann_json).
#include "brickstore/metadata/metadata_notes.h"

#include <nlohmann/json.hpp>

namespace gvx {

std::vector<std::string> MetadataNotes(const std::string& metadata_json) {
  std::vector<std::string> notes;
  const nlohmann::json j = nlohmann::json::parse(metadata_json, nullptr, /*allow_exceptions=*/false);
  if (!j.is_object()) return notes;
  const auto it = j.find("notes");
  if (it == j.end() || !it->is_array()) return notes;
  for (const nlohmann::json& n : *it) {
    if (notes.size() == kMaxNotes) break;
    if (!n.is_string()) continue;
    std::string s = n.get<std::string>();
    if (s.size() > kMaxNoteBytes) {
      size_t cut = kMaxNoteBytes;
      while (cut > 0 && (static_cast<unsigned char>(s[cut]) & 0xC0) == 0x80) --cut;
      s.resize(cut);
    }
    notes.push_back(std::move(s));
  }
  return notes;
}

std::string NotesJsonArray(const std::vector<std::string>& notes) {
  return nlohmann::json(notes).dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
}

}  // namespace gvx

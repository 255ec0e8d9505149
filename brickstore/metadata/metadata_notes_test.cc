// MetadataNotes and NotesJsonArray on well-formed, malformed and oversized metadata.
#include "brickstore/metadata/metadata_notes.h"

#include <gtest/gtest.h>

#include <string>
#include <vector>

namespace gvx {
namespace {

TEST(MetadataNotes, ReadsTheStoresNotesBounded) {
  EXPECT_TRUE(MetadataNotes(R"({"modality": "CT"})").empty());
  EXPECT_TRUE(MetadataNotes("not json").empty());
  EXPECT_TRUE(MetadataNotes(R"({"notes": "a string, not a list"})").empty());
  EXPECT_EQ(MetadataNotes(R"({"notes": ["no PixelSpacing", 3, "b"]})"),
            (std::vector<std::string>{"no PixelSpacing", "b"}));
  std::string many = R"({"notes": [)";
  for (int i = 0; i < 20; ++i) many += std::string(i ? "," : "") + "\"" + std::string(300, 'x') + "\"";
  const std::vector<std::string> notes = MetadataNotes(many + "]}");
  ASSERT_EQ(notes.size(), kMaxNotes);
  for (const std::string& n : notes) EXPECT_EQ(n.size(), kMaxNoteBytes);
  // Cut at a UTF-8 boundary: 255 ASCII bytes, then a 2-byte character that would straddle 256.
  const std::string utf8 = std::string(255, 'a') + "\xc3\xa9" + "tail";
  const std::vector<std::string> cut = MetadataNotes(R"({"notes": [")" + utf8 + R"("]})");
  ASSERT_EQ(cut.size(), 1u);
  EXPECT_EQ(cut[0], std::string(255, 'a'));
}

TEST(NotesJsonArray, EscapesAndNeverThrows) {
  EXPECT_EQ(NotesJsonArray({}), "[]");
  EXPECT_EQ(NotesJsonArray({"a \"b\"", "c\nd"}), R"(["a \"b\"","c\nd"])");
  // Invalid UTF-8 is replaced (U+FFFD), not thrown on.
  EXPECT_EQ(NotesJsonArray({"x\xff"}), "[\"x\xef\xbf\xbd\"]");
}

}  // namespace
}  // namespace gvx

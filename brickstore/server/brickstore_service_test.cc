// The brick store service's helpers that need no server.
#include "brickstore/server/brickstore_service.h"

#include <gtest/gtest.h>

namespace gvx {
namespace {

TEST(MetadataModality, ReadsTheStoresModalityString) {
  EXPECT_EQ(MetadataModality(R"({"modality": "CT", "series_description": "x"})"), "CT");
  EXPECT_EQ(MetadataModality(R"({"modality": "MR"})"), "MR");
}

TEST(MetadataModality, IsEmptyWhereTheMetadataHasNone) {
  EXPECT_EQ(MetadataModality(R"({"spacing": [1, 1, 1]})"), "");
  EXPECT_EQ(MetadataModality(R"({"modality": 3})"), "");  // not a string
  EXPECT_EQ(MetadataModality(R"(["modality", "CT"])"), "");  // not an object
  EXPECT_EQ(MetadataModality("{\"modality\": \"CT\""), "");  // truncated JSON
  EXPECT_EQ(MetadataModality(""), "");
}

}  // namespace
}  // namespace gvx

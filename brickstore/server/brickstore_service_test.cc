// The brick store service's helpers that need no server, and what FetchBricks sends for a
// brick over the send limit (an in-process server).
#include "brickstore/server/brickstore_service.h"

#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cstdio>
#include <string>

#include "brickstore/core/phantom.h"
#include "brickstore/core/prefilter.h"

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

// Every VolumeSummary of ListVolumes carries the modality, so one crafted store with a long
// "modality" made the whole list larger than the send limit. A DICOM modality is at most 16
// characters; anything over 64 bytes is not one.
TEST(MetadataModality, IsEmptyWhereItIsTooLongToBeOne) {
  EXPECT_EQ(MetadataModality(R"({"modality": ")" + std::string(64, 'M') + "\"}"),
            std::string(64, 'M'));
  EXPECT_EQ(MetadataModality(R"({"modality": ")" + std::string(65, 'M') + "\"}"), "");
  EXPECT_EQ(MetadataModality(R"({"modality": ")" + std::string(5 << 20, 'M') + "\"}"), "");
}

// The catalog does not serve a store whose bricks exceed the send limit; should the service
// meet such a brick all the same (here: a catalog without that check), that key gets an error
// and the stream goes on, where gRPC would refuse the message and cancel the whole call.
TEST(BrickStoreService, ABrickOverTheSendLimitIsThatKeysError) {
  std::string root = ::testing::TempDir() + "/gvx_service_test_" + std::to_string(getpid());
  ASSERT_EQ(mkdir(root.c_str(), 0700), 0);
  PhantomOptions po;
  po.dims[0] = po.dims[1] = po.dims[2] = 128;
  PhantomSource ph(po);
  PrefilterOptions pf;
  pf.brick_size = 128;  // one brick of 130^3 uint16: 4.39 MB, over a 4 MiB limit
  pf.extremes = false;
  ASSERT_TRUE(Prefilter(ph, root + "/big.gvx", pf, nullptr).ok());
  VolumeCatalog catalog(root);
  TaskPool pool{2};
  BrickStoreLimits limits;
  limits.max_message_bytes = 4u << 20;
  BrickStoreService service(&catalog, &pool, limits, "", false);
  grpc::ServerBuilder builder;
  builder.RegisterService(&service);
  builder.SetMaxSendMessageSize(int(limits.max_message_bytes));
  std::unique_ptr<grpc::Server> server = builder.BuildAndStart();
  ASSERT_NE(server, nullptr);
  auto stub = gvx::brickstore::v1::BrickStore::NewStub(server->InProcessChannel({}));
  gvx::brickstore::v1::FetchBricksRequest req;
  req.set_volume_id("big");
  req.add_keys();  // level 0, brick 0
  req.add_keys();
  grpc::ClientContext ctx;
  auto reader = stub->FetchBricks(&ctx, req);
  gvx::brickstore::v1::BrickPayload p;
  int n = 0;
  while (reader->Read(&p)) {
    EXPECT_EQ(p.ordinal(), uint32_t(n++));
    EXPECT_EQ(p.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
    EXPECT_NE(p.error_message().find("--max-message-mb"), std::string::npos);
    EXPECT_TRUE(p.data().empty());
  }
  grpc::Status st = reader->Finish();
  EXPECT_TRUE(st.ok()) << st.error_message();
  EXPECT_EQ(n, 2);
  server->Shutdown();
  std::remove((root + "/big.gvx").c_str());
  rmdir(root.c_str());
}

}  // namespace
}  // namespace gvx

# What the tools and services read of a store's metadata JSON beyond the header (its notes).
# Needs nlohmann_json: the top level adds this folder only where it is found, before the render
# core, so that gvx-snap can link it (if(TARGET gvx_metadata)).
add_library(gvx_metadata STATIC ${CMAKE_CURRENT_SOURCE_DIR}/metadata_notes.cc)
target_link_libraries(gvx_metadata PRIVATE nlohmann_json::nlohmann_json)

if(NOT GVX_CORE_ONLY)
  if(NOT TARGET GTest::gtest_main)
    find_package(GTest QUIET)
  endif()
  if(TARGET GTest::gtest_main)
    add_executable(gvx_metadata_test ${CMAKE_CURRENT_SOURCE_DIR}/metadata_notes_test.cc)
    target_link_libraries(gvx_metadata_test gvx_metadata GTest::gtest_main)
    add_test(NAME gvx_metadata_test COMMAND gvx_metadata_test)
  endif()
endif()

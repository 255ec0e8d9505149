# The render node service (gvx-render): gvx.render.v1 over gRPC, fed by a remote gvx-brickstore.
# Needs what brickstore/server needs (gRPC C++, protoc, grpc_cpp_plugin: it builds gvx_proto)
# plus libturbojpeg and libpng; when any is missing the folder is skipped quietly.
# GVX_WITH_GRPC=OFF skips it too. The checks mirror brickstore/server/CMakeLists.txt because
# that folder (which defines gvx_proto) is configured after this one; target names are
# resolved at generate time.
if(GVX_WITH_GRPC STREQUAL "OFF")
  return()
endif()

find_program(GVX_PROTOC protoc)
find_program(GVX_GRPC_CPP_PLUGIN grpc_cpp_plugin)
find_package(gRPC CONFIG QUIET)
set(gvx_svc_have_grpc OFF)
if(gRPC_FOUND AND TARGET gRPC::grpc++)
  set(gvx_svc_have_grpc ON)
else()
  find_package(PkgConfig QUIET)
  if(PkgConfig_FOUND)
    pkg_check_modules(GVX_SVC_GRPCPP QUIET grpc++ protobuf)
    if(GVX_SVC_GRPCPP_FOUND)
      set(gvx_svc_have_grpc ON)
    endif()
  endif()
endif()
find_path(GVX_TURBOJPEG_INCLUDE turbojpeg.h)
find_library(GVX_TURBOJPEG_LIBRARY NAMES turbojpeg libturbojpeg.so.0)
find_package(PNG QUIET)

if(NOT gvx_svc_have_grpc OR NOT GVX_PROTOC OR NOT GVX_GRPC_CPP_PLUGIN OR NOT GVX_TURBOJPEG_INCLUDE
   OR NOT GVX_TURBOJPEG_LIBRARY OR NOT PNG_FOUND OR NOT TARGET gvx_render)
  message(STATUS "GVX: gRPC, libturbojpeg, libpng or the render core missing: skipping gvx-render")
  return()
endif()
message(STATUS "GVX: building gvx-render")

# The frame encoders on their own, so their tests and benchmark need nothing of the service.
add_library(gvx_image_encode STATIC image_encode.cc)
target_include_directories(gvx_image_encode PRIVATE ${GVX_TURBOJPEG_INCLUDE})
target_link_libraries(gvx_image_encode PUBLIC gvx_store ${GVX_TURBOJPEG_LIBRARY} PNG::PNG)

add_library(gvx_render_service STATIC
  remote_brick_source.cc
  view_convert.cc
  render_service.cc)
target_include_directories(gvx_render_service PRIVATE ${GVX_TURBOJPEG_INCLUDE})
target_link_libraries(gvx_render_service PUBLIC gvx_render gvx_proto gvx_brickstore_service
                      gvx_metadata gvx_image_encode ${GVX_TURBOJPEG_LIBRARY} PNG::PNG)

add_executable(gvx-render gvx_render_main.cc)
target_link_libraries(gvx-render gvx_render_service)
set_target_properties(gvx-render PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR})

# The JPEG encoder's benchmark (a program that prints a table) and its tests.
add_executable(gvx-jpeg-bench image_encode_bench.cc)
target_link_libraries(gvx-jpeg-bench gvx_image_encode)
set_target_properties(gvx-jpeg-bench PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR})
if(NOT TARGET GTest::gtest_main)
  find_package(GTest QUIET)
endif()
if(TARGET GTest::gtest_main)
  add_executable(gvx_image_encode_test image_encode_test.cc)
  target_include_directories(gvx_image_encode_test PRIVATE ${GVX_TURBOJPEG_INCLUDE})
  target_link_libraries(gvx_image_encode_test gvx_image_encode GTest::gtest_main)
  add_test(NAME gvx_image_encode_test COMMAND gvx_image_encode_test)
endif()

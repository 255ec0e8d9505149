# The brick store server (gvx-brickstore) and the generated protocol code. Needs gRPC C++ and
# protobuf (Debian: libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler);
# when they are absent the folder is skipped quietly. GVX_WITH_GRPC=OFF skips it, =ON insists.
if(GVX_WITH_GRPC STREQUAL "OFF")
  return()
endif()

find_program(GVX_PROTOC protoc)
find_program(GVX_GRPC_CPP_PLUGIN grpc_cpp_plugin)
find_package(gRPC CONFIG QUIET)
set(gvx_grpc_libs "")
if(gRPC_FOUND AND TARGET gRPC::grpc++)
  find_package(Protobuf QUIET)
  set(gvx_grpc_libs gRPC::grpc++ gRPC::grpc++_reflection)
  if(Protobuf_FOUND)
    list(APPEND gvx_grpc_libs ${Protobuf_LIBRARIES})
  endif()
else()
  find_package(PkgConfig QUIET)
  if(PkgConfig_FOUND)
    pkg_check_modules(GVX_GRPCPP QUIET IMPORTED_TARGET grpc++ protobuf)
    if(GVX_GRPCPP_FOUND)
      set(gvx_grpc_libs PkgConfig::GVX_GRPCPP)
    endif()
  endif()
endif()

if(NOT gvx_grpc_libs OR NOT GVX_PROTOC OR NOT GVX_GRPC_CPP_PLUGIN)
  if(GVX_WITH_GRPC STREQUAL "ON")
    message(FATAL_ERROR "GVX_WITH_GRPC=ON but gRPC C++, protoc or grpc_cpp_plugin is missing")
  endif()
  message(STATUS "GVX: gRPC not found, skipping gvx-brickstore")
  return()
endif()
message(STATUS "GVX: gRPC found, building gvx-brickstore")

# --- generated code from protocol/ into the build folder ---------------------------------------
set(gvx_proto_root ${CMAKE_SOURCE_DIR}/protocol)
set(gvx_proto_out ${CMAKE_BINARY_DIR}/generated/proto)
set(gvx_protos gvx/brickstore/v1/brickstore.proto gvx/render/v1/render.proto)
set(gvx_proto_srcs "")
foreach(proto ${gvx_protos})
  string(REGEX REPLACE "\\.proto$" "" stem ${proto})
  set(outs ${gvx_proto_out}/${stem}.pb.cc ${gvx_proto_out}/${stem}.pb.h
           ${gvx_proto_out}/${stem}.grpc.pb.cc ${gvx_proto_out}/${stem}.grpc.pb.h)
  add_custom_command(
    OUTPUT ${outs}
    COMMAND ${CMAKE_COMMAND} -E make_directory ${gvx_proto_out}
    COMMAND ${GVX_PROTOC} -I ${gvx_proto_root} --cpp_out=${gvx_proto_out}
            --grpc_out=${gvx_proto_out} --plugin=protoc-gen-grpc=${GVX_GRPC_CPP_PLUGIN}
            ${gvx_proto_root}/${proto}
    DEPENDS ${gvx_proto_root}/${proto}
    COMMENT "protoc ${proto}"
    VERBATIM)
  list(APPEND gvx_proto_srcs ${gvx_proto_out}/${stem}.pb.cc ${gvx_proto_out}/${stem}.grpc.pb.cc)
endforeach()

# Both packages' messages and stubs, for the brick store and (later) the render node.
add_library(gvx_proto STATIC ${gvx_proto_srcs})
target_include_directories(gvx_proto PUBLIC ${gvx_proto_out})
target_link_libraries(gvx_proto PUBLIC ${gvx_grpc_libs})
target_compile_options(gvx_proto PRIVATE -Wno-extra -Wno-unused-parameter)

add_library(gvx_brickstore_service STATIC
  auth.cc
  volume_catalog.cc
  brickstore_service.cc
  task_pool.cc
  write_stall.cc)
target_link_libraries(gvx_brickstore_service PUBLIC gvx_proto gvx_store PRIVATE nlohmann_json::nlohmann_json)
# A TLS certificate and key that do not match are named before gRPC sees them (auth.cc,
# CheckKeyPair), with the OpenSSL that gRPC is built on and links: Debian's gRPC lists
# OpenSSL::Crypto (CMake) or openssl (pkg-config) among its own libraries. A gRPC on BoringSSL
# lists neither, and OpenSSL is then not linked beside it (the two export the same symbols).
set(gvx_grpc_openssl OFF)
if(TARGET gRPC::grpc)
  get_target_property(gvx_grpc_core_libs gRPC::grpc INTERFACE_LINK_LIBRARIES)
  if(gvx_grpc_core_libs AND "OpenSSL::Crypto" IN_LIST gvx_grpc_core_libs
     AND TARGET OpenSSL::Crypto)
    set(gvx_grpc_openssl ON)
    target_link_libraries(gvx_brickstore_service PRIVATE OpenSSL::Crypto)
  endif()
elseif(GVX_GRPCPP_FOUND AND "crypto" IN_LIST GVX_GRPCPP_LIBRARIES)
  set(gvx_grpc_openssl ON)  # PkgConfig::GVX_GRPCPP already links it, with its include path
endif()
option(GVX_TLS_PAIR_CHECK "Check that --tls-key matches --tls-cert (where gRPC links OpenSSL)" ON)
if(gvx_grpc_openssl AND GVX_TLS_PAIR_CHECK)
  target_compile_definitions(gvx_brickstore_service PRIVATE GVX_TLS_PAIR_CHECK=1)
else()
  target_compile_definitions(gvx_brickstore_service PRIVATE GVX_TLS_PAIR_CHECK=0)
endif()
message(STATUS "GVX: gRPC links OpenSSL: ${gvx_grpc_openssl}, "
               "GVX_TLS_PAIR_CHECK=${GVX_TLS_PAIR_CHECK}")

add_executable(gvx-brickstore gvx_brickstore_main.cc)
target_link_libraries(gvx-brickstore gvx_brickstore_service)
# Keep the binary in the build root beside the other tools (tests look there).
set_target_properties(gvx-brickstore PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR})

if(GTest_FOUND)
  add_executable(gvx_brickstore_server_test auth_test.cc volume_catalog_test.cc
                 brickstore_service_test.cc)
  target_link_libraries(gvx_brickstore_server_test gvx_brickstore_service GTest::gtest_main)
  add_test(NAME gvx_brickstore_server_test COMMAND gvx_brickstore_server_test)
endif()

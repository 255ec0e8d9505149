# GVX: out-of-core GigaVoxels rendering of large medical scans.
#
# The core (brick format, reader/writer, pre-filter, octree, pools, LRU, ray marcher) needs only
# a C++17 compiler and, optionally, the CUDA toolkit. Every heavy library sits in an adapter
# behind one option: GVX_WITH_VTK, GVX_WITH_OPENVDB, GVX_WITH_GRPC. GVX_CORE_ONLY=ON builds the
# core, the CUDA back end and the benchmarks with nothing else (the GPU machine's build).
cmake_minimum_required(VERSION 3.20)
project(gvx LANGUAGES C CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_POSITION_INDEPENDENT_CODE ON)
# Every tool lands in the top of the build folder (build/gvx-snap, build/gvx-prefilter, ...).
set(CMAKE_RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR})
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

option(GVX_CORE_ONLY "Build only the dependency-free core, CUDA back end and benchmarks" OFF)
option(GVX_SANITIZE "Build with AddressSanitizer and UndefinedBehaviorSanitizer" OFF)
set(GVX_WITH_CUDA AUTO CACHE STRING "Build the CUDA back end (AUTO, ON, OFF)")
set(GVX_WITH_VTK AUTO CACHE STRING "Build the VTK readers and client pieces (AUTO, ON, OFF)")
set(GVX_WITH_OPENVDB AUTO CACHE STRING "Build the OpenVDB reader (AUTO, ON, OFF)")
set(GVX_WITH_GRPC AUTO CACHE STRING "Build the gRPC services (AUTO, ON, OFF)")
option(GVX_REQUIRE_GTEST "Fail when GoogleTest is missing instead of building no C++ tests" OFF)
if(GVX_REQUIRE_GTEST AND NOT GVX_CORE_ONLY)
  find_package(GTest REQUIRED)
endif()

add_compile_options($<$<COMPILE_LANGUAGE:CXX>:-Wall> $<$<COMPILE_LANGUAGE:CXX>:-Wextra>
                    $<$<COMPILE_LANGUAGE:CXX>:-Wno-unused-parameter>)
# x86-64-v2 (SSE4.2, 2009 and later): floorf and the fixed-point texel weights of the CPU
# sampler become single instructions. Every machine GVX targets has it.
if(CMAKE_SYSTEM_PROCESSOR MATCHES "x86_64|AMD64")
  add_compile_options($<$<COMPILE_LANGUAGE:CXX>:-march=x86-64-v2>)
endif()
# No contraction of a * b + c into FMA in C++ (the CPU sampler's arithmetic is the reference the
# CUDA software filter reproduces bit for bit, see server/core/sampler.h).
add_compile_options($<$<COMPILE_LANGUAGE:CXX>:-ffp-contract=off>)
if(GVX_SANITIZE)
  add_compile_options(-fsanitize=address,undefined -fno-omit-frame-pointer)
  add_link_options(-fsanitize=address,undefined)
endif()

# --- CUDA -------------------------------------------------------------------------------------
set(GVX_HAVE_CUDA OFF)
if(NOT GVX_WITH_CUDA STREQUAL "OFF")
  include(CheckLanguage)
  check_language(CUDA)
  if(CMAKE_CUDA_COMPILER)
    if(NOT DEFINED CMAKE_CUDA_ARCHITECTURES)
      set(CMAKE_CUDA_ARCHITECTURES 90)
    endif()
    enable_language(CUDA)
    set(CMAKE_CUDA_STANDARD 17)
    set(GVX_HAVE_CUDA ON)
    find_package(CUDAToolkit REQUIRED)
  elseif(GVX_WITH_CUDA STREQUAL "ON")
    message(FATAL_ERROR "GVX_WITH_CUDA=ON but no CUDA compiler was found")
  endif()
endif()
message(STATUS "GVX: CUDA back end ${GVX_HAVE_CUDA}")

# --- compression (optional in the core) -------------------------------------------------------
find_path(ZSTD_INCLUDE_DIR zstd.h)
find_library(ZSTD_LIBRARY NAMES zstd libzstd.so.1)
find_path(LZ4_INCLUDE_DIR lz4.h)
find_library(LZ4_LIBRARY NAMES lz4 liblz4.so.1)

include_directories(${CMAKE_SOURCE_DIR})
enable_testing()

# --- the dependency-free store core -----------------------------------------------------------
add_library(gvx_store STATIC
  brickstore/core/atomic_file.cc
  brickstore/core/crc32c.cc
  brickstore/core/codec.cc
  brickstore/core/thread_pool.cc
  brickstore/core/slab_source.cc
  brickstore/core/store_writer.cc
  brickstore/core/store_reader.cc
  brickstore/core/prefilter.cc
  brickstore/core/progress.cc
  brickstore/core/phantom.cc)
find_package(Threads REQUIRED)
target_link_libraries(gvx_store PUBLIC Threads::Threads)
if(ZSTD_INCLUDE_DIR AND ZSTD_LIBRARY)
  target_compile_definitions(gvx_store PRIVATE GVX_HAVE_ZSTD=1)
  target_include_directories(gvx_store PRIVATE ${ZSTD_INCLUDE_DIR})
  target_link_libraries(gvx_store PUBLIC ${ZSTD_LIBRARY})
endif()
if(LZ4_INCLUDE_DIR AND LZ4_LIBRARY)
  target_compile_definitions(gvx_store PRIVATE GVX_HAVE_LZ4=1)
  target_include_directories(gvx_store PRIVATE ${LZ4_INCLUDE_DIR})
  target_link_libraries(gvx_store PUBLIC ${LZ4_LIBRARY})
endif()

add_executable(gvx-phantom brickstore/tools/gvx_phantom.cc)
target_link_libraries(gvx-phantom gvx_store)

# --- the store's metadata JSON (nlohmann_json): its notes, for gvx-snap and the services ------
# Required outside the core; in the core-only build taken where found, so that gvx-snap prints a
# store's notes there too (without it, gvx-snap is built without them and says so).
if(NOT GVX_CORE_ONLY)
  find_package(nlohmann_json 3 REQUIRED)
else()
  find_package(nlohmann_json 3 QUIET)
endif()
set(GVX_HAVE_METADATA OFF)
if(nlohmann_json_FOUND)
  set(GVX_HAVE_METADATA ON)
  add_subdirectory(brickstore/metadata)
endif()
message(STATUS "GVX: store notes in gvx-snap ${GVX_HAVE_METADATA}")

# --- the render core (CPU) and its CUDA back end ----------------------------------------------
if(EXISTS ${CMAKE_SOURCE_DIR}/server/core/CMakeLists.txt)
  add_subdirectory(server/core)
endif()

if(NOT GVX_CORE_ONLY)
  # Readers: raw always; VTK (NIfTI, NRRD, MetaImage, DICOM) and OpenVDB when found.
  add_library(gvx_readers STATIC
    brickstore/readers/input.cc
    brickstore/readers/raw_reader.cc
    brickstore/readers/unavailable_readers.cc)
  target_link_libraries(gvx_readers PUBLIC gvx_store nlohmann_json::nlohmann_json)
  if(EXISTS ${CMAKE_SOURCE_DIR}/brickstore/readers/vtk/CMakeLists.txt)
    add_subdirectory(brickstore/readers/vtk)
  endif()
  if(EXISTS ${CMAKE_SOURCE_DIR}/brickstore/readers/openvdb/CMakeLists.txt)
    add_subdirectory(brickstore/readers/openvdb)
  endif()

  add_executable(gvx-prefilter brickstore/tools/gvx_prefilter.cc)
  target_link_libraries(gvx-prefilter gvx_readers)
  add_executable(gvx-inspect brickstore/tools/gvx_inspect.cc)
  target_link_libraries(gvx-inspect gvx_store nlohmann_json::nlohmann_json)

  find_package(GTest)
  if(GTest_FOUND)
    add_executable(gvx_store_test
      brickstore/core/atomic_file_test.cc
      brickstore/core/store_test.cc
      brickstore/core/prefilter_test.cc)
    target_link_libraries(gvx_store_test gvx_store GTest::gtest_main)
    add_test(NAME gvx_store_test COMMAND gvx_store_test)
  endif()

  if(EXISTS ${CMAKE_SOURCE_DIR}/server/service/CMakeLists.txt)
    add_subdirectory(server/service)
  endif()
  if(EXISTS ${CMAKE_SOURCE_DIR}/brickstore/server/CMakeLists.txt)
    add_subdirectory(brickstore/server)
  endif()
endif()

if(EXISTS ${CMAKE_SOURCE_DIR}/bench/CMakeLists.txt)
  add_subdirectory(bench)
endif()

# The render core: dependency-free C++17 (CPU back end), plus the CUDA back end when nvcc is
# found. gvx-snap and gvx-bench link it; so do the tests.
set(GVX_RENDER_SOURCES
  ${CMAKE_SOURCE_DIR}/server/core/brick_source.cc
  ${CMAKE_SOURCE_DIR}/server/core/camera.cc
  ${CMAKE_SOURCE_DIR}/server/core/cpu_backend.cc
  ${CMAKE_SOURCE_DIR}/server/core/reference.cc
  ${CMAKE_SOURCE_DIR}/server/core/renderer.cc
  ${CMAKE_SOURCE_DIR}/server/core/transfer_function.cc)
if(GVX_HAVE_CUDA)
  list(APPEND GVX_RENDER_SOURCES ${CMAKE_SOURCE_DIR}/server/cuda/cuda_backend.cu
                                 ${CMAKE_SOURCE_DIR}/server/cuda/texture_probe.cu)
else()
  list(APPEND GVX_RENDER_SOURCES ${CMAKE_SOURCE_DIR}/server/core/cuda_stub.cc)
endif()
add_library(gvx_render STATIC ${GVX_RENDER_SOURCES})
target_link_libraries(gvx_render PUBLIC gvx_store)
if(GVX_HAVE_CUDA)
  # Static CUDA runtime: the same binaries run on machines without a GPU or driver (the CUDA
  # back end then reports no device and the CPU back end renders), e.g. the CPU containers.
  target_link_libraries(gvx_render PUBLIC CUDA::cudart_static)
  set_target_properties(gvx_render PROPERTIES CUDA_SEPARABLE_COMPILATION OFF)
  target_compile_options(gvx_render PRIVATE $<$<COMPILE_LANGUAGE:CUDA>:--expt-relaxed-constexpr -lineinfo>)
endif()

# Image files (PNG through libpng when found, PPM and PAM always), written atomically.
find_package(PNG QUIET)
add_library(gvx_image_io STATIC ${CMAKE_SOURCE_DIR}/server/tools/image_io.cc)
target_link_libraries(gvx_image_io PUBLIC gvx_render)
if(PNG_FOUND)
  # PUBLIC: whoever links the writers (image_io_test) knows whether PNG is among them.
  target_compile_definitions(gvx_image_io PUBLIC GVX_HAVE_PNG=1)
  target_link_libraries(gvx_image_io PRIVATE PNG::PNG)
endif()

add_executable(gvx-snap ${CMAKE_SOURCE_DIR}/server/tools/gvx_snap.cc)
target_link_libraries(gvx-snap gvx_render gvx_image_io)
# The store's notes (an assumed pixel spacing, ...) need the metadata library (nlohmann_json);
# without it gvx-snap says that it cannot show them.
if(TARGET gvx_metadata)
  target_compile_definitions(gvx-snap PRIVATE GVX_HAVE_METADATA_NOTES=1)
  target_link_libraries(gvx-snap gvx_metadata)
endif()

# The randomized differential check (differential.h): differential_test runs it on the CPU,
# gvx-render-check --differential on every device present.
add_library(gvx_differential STATIC ${CMAKE_SOURCE_DIR}/server/core/differential.cc)
target_link_libraries(gvx_differential PUBLIC gvx_render PRIVATE gvx_image_io)

# A CPU-vs-CUDA parity and reference check that needs no test framework (runs on the GPU
# machine, where GoogleTest is absent).
add_executable(gvx-render-check ${CMAKE_SOURCE_DIR}/server/tools/gvx_render_check.cc)
target_link_libraries(gvx-render-check gvx_differential)
add_test(NAME gvx_render_check COMMAND gvx-render-check --quick)

find_package(GTest QUIET)
if(GTest_FOUND AND NOT GVX_CORE_ONLY)
  add_executable(gvx_render_test
    ${CMAKE_SOURCE_DIR}/server/core/lru_test.cc
    ${CMAKE_SOURCE_DIR}/server/core/renderer_test.cc
    ${CMAKE_SOURCE_DIR}/server/core/node_pool_test.cc
    ${CMAKE_SOURCE_DIR}/server/core/cpu_simd_test.cc
    ${CMAKE_SOURCE_DIR}/server/core/sampler_test.cc
    ${CMAKE_SOURCE_DIR}/server/core/differential_test.cc
    ${CMAKE_SOURCE_DIR}/server/tools/image_io_test.cc)
  target_link_libraries(gvx_render_test gvx_differential gvx_image_io GTest::gtest_main)
  add_test(NAME gvx_render_test COMMAND gvx_render_test)
endif()

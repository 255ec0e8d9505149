# Benchmarks (programs that print tables). gvx-bench needs CUDA and builds with the toolkit
# alone; the Python drivers (prefilter.py, brickstore_bench.py, ...) use the built tools.
if(GVX_HAVE_CUDA)
  add_executable(gvx-bench ${CMAKE_SOURCE_DIR}/bench/gvx_bench.cu)
  target_link_libraries(gvx-bench gvx_render CUDA::cudart_static)
  target_compile_options(gvx-bench PRIVATE $<$<COMPILE_LANGUAGE:CUDA>:--expt-relaxed-constexpr -lineinfo>)
endif()

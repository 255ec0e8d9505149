# OpenVDB reader: .vdb float/double grids. Adds its source to gvx_readers when OpenVDB is found;
# otherwise does nothing and unavailable_readers.cc reports it. OpenVDB headers stay here.
if(GVX_WITH_OPENVDB STREQUAL "OFF")
  return()
endif()
# Found by header and library directly: Debian's FindOpenVDB.cmake also demands the Boost
# iostreams CMake package, which libopenvdb-dev does not pull in, and the reader needs neither.
find_path(GVX_OPENVDB_INCLUDE_DIR openvdb/openvdb.h)
find_library(GVX_OPENVDB_LIBRARY openvdb)
find_package(TBB QUIET)
# OpenVDB headers use Imath (half) directly, so its library must be on the link line too.
find_library(GVX_IMATH_LIBRARY NAMES Imath Imath-3_1)
if(NOT GVX_OPENVDB_INCLUDE_DIR OR NOT GVX_OPENVDB_LIBRARY OR NOT TBB_FOUND)
  if(GVX_WITH_OPENVDB STREQUAL "ON")
    message(FATAL_ERROR "GVX_WITH_OPENVDB=ON but OpenVDB was not found")
  endif()
  message(STATUS "GVX: OpenVDB reader OFF")
  return()
endif()
message(STATUS "GVX: OpenVDB reader ON (${GVX_OPENVDB_LIBRARY})")
target_sources(gvx_readers PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/vdb_reader.cc)
target_compile_definitions(gvx_readers PRIVATE GVX_HAVE_OPENVDB=1)
target_include_directories(gvx_readers PRIVATE ${GVX_OPENVDB_INCLUDE_DIR})
target_link_libraries(gvx_readers PRIVATE ${GVX_OPENVDB_LIBRARY} TBB::tbb)
if(GVX_IMATH_LIBRARY)
  target_link_libraries(gvx_readers PRIVATE ${GVX_IMATH_LIBRARY})
endif()

# Writes the known grids the Python tests check the reader against.
add_executable(gvx-vdb-testgen ${CMAKE_CURRENT_SOURCE_DIR}/vdb_testgen.cc)
set_target_properties(gvx-vdb-testgen PROPERTIES RUNTIME_OUTPUT_DIRECTORY ${CMAKE_BINARY_DIR})
target_include_directories(gvx-vdb-testgen PRIVATE ${GVX_OPENVDB_INCLUDE_DIR})
target_link_libraries(gvx-vdb-testgen PRIVATE ${GVX_OPENVDB_LIBRARY} TBB::tbb)
if(GVX_IMATH_LIBRARY)
  target_link_libraries(gvx-vdb-testgen PRIVATE ${GVX_IMATH_LIBRARY})
endif()

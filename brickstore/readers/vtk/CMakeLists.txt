# VTK readers: NIfTI-1/2, NRRD, MetaImage (VTK IOImage) and DICOM series (vtk-dicom, GDCM).
# Adds its sources to gvx_readers when VTK and vtk-dicom are found; otherwise does nothing, and
# unavailable_readers.cc reports the missing library. VTK headers stay inside this folder.
if(GVX_WITH_VTK STREQUAL "OFF")
  return()
endif()
find_package(VTK 9 QUIET COMPONENTS CommonCore CommonDataModel CommonExecutionModel IOImage zlib)
find_package(DICOM QUIET)
if(NOT VTK_FOUND OR NOT DICOM_FOUND)
  if(GVX_WITH_VTK STREQUAL "ON")
    message(FATAL_ERROR "GVX_WITH_VTK=ON but VTK 9 or vtk-dicom was not found")
  endif()
  message(STATUS "GVX: VTK readers OFF (VTK ${VTK_FOUND}, vtk-dicom ${DICOM_FOUND})")
  return()
endif()
message(STATUS "GVX: VTK readers ON (VTK ${VTK_VERSION}, vtk-dicom ${DICOM_VERSION})")
target_sources(gvx_readers PRIVATE
  ${CMAKE_CURRENT_SOURCE_DIR}/vtk_slab_source.cc
  ${CMAKE_CURRENT_SOURCE_DIR}/image_readers.cc
  ${CMAKE_CURRENT_SOURCE_DIR}/dicom_reader.cc)
target_compile_definitions(gvx_readers PRIVATE GVX_HAVE_VTK=1)
target_link_libraries(gvx_readers PRIVATE VTK::CommonCore VTK::CommonDataModel
  VTK::CommonExecutionModel VTK::IOImage VTK::zlib ${DICOM_LIBRARIES})

# rigcal.targets._apriltag: libapriltag 3.3 bound with pybind11, every native/*.cc
# (bindings, families, refinement kernels; the template fit uses Eigen).  Debian's apriltag.pc has no Cflags,
# so use the CMake package; image_u8/zarray live in apriltag-utils.
find_package(apriltag REQUIRED CONFIG)
file(GLOB APRILTAG_SOURCES CONFIGURE_DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/native/*.cc)
pybind11_add_module(_apriltag ${APRILTAG_SOURCES})
target_include_directories(_apriltag PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/native)
find_package(Threads REQUIRED)
target_link_libraries(_apriltag PRIVATE apriltag::apriltag apriltag::apriltag-utils Eigen3::Eigen
                      Threads::Threads)
# The template fit's normal equations are Eigen float products: built for this machine's vector
# units (the editable install compiles where it runs) they use its widest vectors and FMA
# instead of SSE2.  RIGCAL_NATIVE_ARCH=OFF builds a portable module.
option(RIGCAL_NATIVE_ARCH "compile the AprilTag kernels with -march=native" ON)
include(CheckCXXCompilerFlag)
check_cxx_compiler_flag(-march=native RIGCAL_HAS_MARCH_NATIVE)
if(RIGCAL_NATIVE_ARCH AND RIGCAL_HAS_MARCH_NATIVE)
  target_compile_options(_apriltag PRIVATE -march=native)
endif()
install(TARGETS _apriltag LIBRARY DESTINATION rigcal/targets)

# rigcal.targets._edges (disk/ellipse kernels) has its own folder and CMake file.
if(EXISTS ${CMAKE_CURRENT_SOURCE_DIR}/native/edges/CMakeLists.txt)
  add_subdirectory(native/edges)
endif()

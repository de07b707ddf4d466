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
# Portable by default: the x86-64 baseline (SSE2), so a build gives the same numbers on every
# CPU (-march=native changes Eigen's vector widths, hence its summation order). For this
# machine's widest vectors and FMA: CMAKE_ARGS=-DRIGCAL_NATIVE_ARCH=ON make setup.
option(RIGCAL_NATIVE_ARCH "compile the AprilTag kernels with -march=native" OFF)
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

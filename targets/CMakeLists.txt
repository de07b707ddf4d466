# rigcal.targets._apriltag: libapriltag 3.3 bound with pybind11.
# Debian's apriltag.pc has no Cflags, so use the CMake package; image_u8/zarray
# live in apriltag-utils.
find_package(apriltag REQUIRED CONFIG)
pybind11_add_module(_apriltag native/apriltag_bindings.cc native/families.cc)
target_include_directories(_apriltag PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/native)
target_link_libraries(_apriltag PRIVATE apriltag::apriltag apriltag::apriltag-utils)
install(TARGETS _apriltag LIBRARY DESTINATION rigcal/targets)

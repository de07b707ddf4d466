# The least-squares engine of recon (Ceres), one module of two translation units:
# rigcal.recon._least_squares (recon/least_squares.py validates every input first).
pybind11_add_module(_least_squares native/least_squares.cc native/devernay_problems.cc)
target_include_directories(_least_squares PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/native)
target_link_libraries(_least_squares PRIVATE Eigen3::Eigen Ceres::ceres)
install(TARGETS _least_squares LIBRARY DESTINATION rigcal/recon)

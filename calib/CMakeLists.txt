pybind11_add_module(_native native/bindings.cc)
target_include_directories(_native PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/native)
target_link_libraries(_native PRIVATE Eigen3::Eigen Ceres::ceres)
install(TARGETS _native LIBRARY DESTINATION rigcal/calib)

# Bundle adjuster (Ceres): rigcal.calib._bundle.  bundle_costs.h holds the
# residuals (the autodiff specification and the analytic view blocks),
# bundle_problem.{h,cc} the problem and its solver, bundle_bindings.cc the
# Python interface.
pybind11_add_module(_bundle native/bundle_problem.cc native/bundle_bindings.cc)
target_include_directories(_bundle PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/native)
target_link_libraries(_bundle PRIVATE Eigen3::Eigen Ceres::ceres)
install(TARGETS _bundle LIBRARY DESTINATION rigcal/calib)

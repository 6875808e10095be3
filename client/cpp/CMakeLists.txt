# prr's C++ client library (prr::client): the Policy service and remote environments (`attach`),
# on Debian's gRPC and protobuf (found with pkg-config), with the prr.v1 messages generated from
# the repository's proto/ at build time. Use it with add_subdirectory(client/cpp) or, installed,
# find_package(prr); docs/cpp-client.md shows both.
cmake_minimum_required(VERSION 3.18)
project(prr VERSION 0.1.0 LANGUAGES CXX)

include(GNUInstallDirs)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE AND CMAKE_SOURCE_DIR STREQUAL CMAKE_CURRENT_SOURCE_DIR)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(PkgConfig REQUIRED)
# GLOBAL: a project that adds this folder links prr::client, and with it this target.
pkg_check_modules(PRR_GRPC REQUIRED IMPORTED_TARGET GLOBAL grpc++ protobuf)
find_program(PRR_PROTOC protoc REQUIRED)
find_program(PRR_GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)
set(PRR_PROTO_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../../proto" CACHE PATH "the prr.v1 .proto files")

# The prr.v1 messages and stubs, generated into the build folder.
set(PRR_GEN "${CMAKE_CURRENT_BINARY_DIR}/gen")
set(PRR_PROTO_SRCS)
set(PRR_PROTO_HDRS)
foreach(name common environments models policy training)
  set(proto "${PRR_PROTO_DIR}/prr/v1/${name}.proto")
  set(srcs "${PRR_GEN}/prr/v1/${name}.pb.cc" "${PRR_GEN}/prr/v1/${name}.grpc.pb.cc")
  set(hdrs "${PRR_GEN}/prr/v1/${name}.pb.h" "${PRR_GEN}/prr/v1/${name}.grpc.pb.h")
  add_custom_command(
    OUTPUT ${srcs} ${hdrs}
    COMMAND ${CMAKE_COMMAND} -E make_directory "${PRR_GEN}"
    COMMAND ${PRR_PROTOC} -I "${PRR_PROTO_DIR}" --cpp_out "${PRR_GEN}" --grpc_out "${PRR_GEN}"
            --plugin=protoc-gen-grpc=${PRR_GRPC_CPP_PLUGIN} "${proto}"
    DEPENDS "${proto}")
  list(APPEND PRR_PROTO_SRCS ${srcs})
  list(APPEND PRR_PROTO_HDRS ${hdrs})
endforeach()

add_library(prr_client STATIC src/client.cpp src/attach.cpp ${PRR_PROTO_SRCS})
add_library(prr::client ALIAS prr_client)
set_target_properties(prr_client PROPERTIES EXPORT_NAME client OUTPUT_NAME prr-client
                                            POSITION_INDEPENDENT_CODE ON)
target_include_directories(prr_client PUBLIC
  "$<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/include>"
  "$<BUILD_INTERFACE:${PRR_GEN}>"
  "$<INSTALL_INTERFACE:${CMAKE_INSTALL_INCLUDEDIR}>")
target_link_libraries(prr_client PUBLIC PkgConfig::PRR_GRPC)
# Warnings for the hand-written files only: the generated ones are protoc's.
set_source_files_properties(src/client.cpp src/attach.cpp PROPERTIES COMPILE_OPTIONS "-Wall;-Wextra")
set_source_files_properties(${PRR_PROTO_SRCS} PROPERTIES COMPILE_OPTIONS "-w")

# The tests against a real prrd (run-tests.sh starts them) and the example of docs/cpp-client.md.
option(PRR_BUILD_TESTS "build prr-client-tests" OFF)
if(PRR_BUILD_TESTS)
  add_executable(prr-client-tests tests/client_test.cpp tests/daemon.cpp)
  target_compile_options(prr-client-tests PRIVATE -Wall -Wextra)
  target_link_libraries(prr-client-tests PRIVATE prr::client)
endif()

# find_package(prr): the library, its headers (with the generated ones) and prrConfig.cmake.
include(CMakePackageConfigHelpers)
install(TARGETS prr_client EXPORT prrTargets ARCHIVE DESTINATION ${CMAKE_INSTALL_LIBDIR})
install(DIRECTORY include/prr DESTINATION ${CMAKE_INSTALL_INCLUDEDIR})
install(FILES ${PRR_PROTO_HDRS} DESTINATION ${CMAKE_INSTALL_INCLUDEDIR}/prr/v1)
set(PRR_CMAKE_DIR ${CMAKE_INSTALL_LIBDIR}/cmake/prr)
install(EXPORT prrTargets NAMESPACE prr:: DESTINATION ${PRR_CMAKE_DIR})
configure_package_config_file(cmake/prrConfig.cmake.in "${CMAKE_CURRENT_BINARY_DIR}/prrConfig.cmake"
  INSTALL_DESTINATION ${PRR_CMAKE_DIR})
write_basic_package_version_file("${CMAKE_CURRENT_BINARY_DIR}/prrConfigVersion.cmake"
  COMPATIBILITY SameMinorVersion)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/prrConfig.cmake" "${CMAKE_CURRENT_BINARY_DIR}/prrConfigVersion.cmake"
  DESTINATION ${PRR_CMAKE_DIR})

# The duel game: a C++17 game that trains its fighters through prrd and plays them over gRPC.
# Debian's gRPC and protobuf (scripts/setup.sh installs them), found with pkg-config.
cmake_minimum_required(VERSION 3.18)
project(duel LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()
add_compile_options(-Wall -Wextra)

# The game's rules, with no network: what the tests and the bench use.
add_library(duel_core STATIC
  src/roles.cpp src/game.cpp src/scripted.cpp src/observation.cpp src/match.cpp src/render.cpp)
target_include_directories(duel_core PUBLIC include)

enable_testing()
add_executable(duel_tests tests/game_test.cpp)
target_link_libraries(duel_tests PRIVATE duel_core)
add_test(NAME duel_rules COMMAND duel_tests)

# The protocol: C++ code generated from the repository's proto/ at build time.
find_package(PkgConfig REQUIRED)
pkg_check_modules(GRPC REQUIRED IMPORTED_TARGET grpc++ protobuf)
find_program(PROTOC protoc REQUIRED)
find_program(GRPC_CPP_PLUGIN grpc_cpp_plugin REQUIRED)
set(PRR_PROTO_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../../proto" CACHE PATH "the prr.v1 .proto files")
set(GEN "${CMAKE_CURRENT_BINARY_DIR}/gen")
set(PROTO_SRCS)
foreach(name common environments policy)
  set(proto "${PRR_PROTO_DIR}/prr/v1/${name}.proto")
  set(out "${GEN}/prr/v1/${name}.pb.cc" "${GEN}/prr/v1/${name}.grpc.pb.cc")
  add_custom_command(
    OUTPUT ${out} "${GEN}/prr/v1/${name}.pb.h" "${GEN}/prr/v1/${name}.grpc.pb.h"
    COMMAND ${CMAKE_COMMAND} -E make_directory "${GEN}"
    COMMAND ${PROTOC} -I "${PRR_PROTO_DIR}" --cpp_out "${GEN}" --grpc_out "${GEN}"
            --plugin=protoc-gen-grpc=${GRPC_CPP_PLUGIN} "${proto}"
    DEPENDS "${proto}")
  list(APPEND PROTO_SRCS ${out})
endforeach()
add_library(duel_proto STATIC ${PROTO_SRCS})
target_include_directories(duel_proto PUBLIC "${GEN}")
target_link_libraries(duel_proto PUBLIC PkgConfig::GRPC)
target_compile_options(duel_proto PRIVATE -w)

add_executable(duel-game src/main.cpp src/cli.cpp src/net.cpp src/attach.cpp src/play.cpp src/bench.cpp)
target_link_libraries(duel-game PRIVATE duel_core duel_proto)

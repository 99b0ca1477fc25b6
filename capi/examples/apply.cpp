// Example of the C++ wrapper (include/steermap.hpp); same command line as apply.c:
//
//   apply_cpp ARTIFACT        load + deep-validate, then steer a zero block at step 0 from two
//                             threads sharing one Prepared (one Scratch each) and check that
//                             both got the same result
//   apply_cpp --script FILE   the test driver's commands (see apply.c)
//
// Build: c++ -std=c++17 -Icapi/include capi/examples/apply.cpp -Ltarget/release -lsteermap_capi
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <optional>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "steermap.hpp"

namespace {

int demo(const std::string &path) {
    auto artifact = steermap::Artifact::from_path(path);
    artifact.validate_deep();
    std::cout << "manifest: " << artifact.manifest_json() << "\n";
    const steermap::Prepared prepared(artifact);
    const std::size_t n_tokens = prepared.tokens().back() + 1;

    std::vector<std::size_t> results[2];
    std::vector<float> blocks[2];
    std::vector<std::thread> threads;
    for (int i = 0; i < 2; i++) {
        threads.emplace_back([&, i] {
            steermap::Scratch scratch(prepared);  // per thread; `prepared` is shared
            blocks[i].assign(n_tokens * prepared.hidden_size(), 0.0f);
            results[i] = prepared.apply(scratch, 0, blocks[i], n_tokens, prepared.default_alpha());
        });
    }
    for (auto &t : threads) t.join();
    if (results[0] != results[1] || blocks[0] != blocks[1]) {
        std::cerr << "threads disagree\n";
        return 1;
    }
    std::cout << "step 0: " << results[0].size() << " of " << prepared.num_tokens()
              << " selected tokens steered (same in both threads)\n";
    return 0;
}

std::vector<float> read_floats(const std::string &path, std::size_t len) {
    std::vector<float> v(len);
    std::ifstream f(path, std::ios::binary);
    if (!f.read(reinterpret_cast<char *>(v.data()), static_cast<std::streamsize>(len * sizeof(float))))
        throw std::runtime_error("cannot read " + path);
    return v;
}

void write_floats(const std::string &path, const std::vector<float> &v) {
    std::ofstream f(path, std::ios::binary);
    f.write(reinterpret_cast<const char *>(v.data()), static_cast<std::streamsize>(v.size() * sizeof(float)));
    if (!f) throw std::runtime_error("cannot write " + path);
}

int script(std::istream &in) {
    struct Loaded {
        steermap::Prepared prepared;
        steermap::Scratch scratch;
        explicit Loaded(const steermap::Artifact &a) : prepared(a), scratch(prepared) {}
    };
    std::optional<Loaded> loaded;
    std::vector<std::size_t> steered;
    std::string line;
    while (std::getline(in, line)) {
        std::istringstream words(line);
        std::string command;
        words >> command;
        if (command == "load") {
            int deep = 0;
            std::string path;
            words >> deep >> path;
            loaded.reset();
            try {
                auto artifact = steermap::Artifact::from_path(path);
                if (deep) artifact.validate_deep();
                loaded.emplace(artifact);
                std::cout << "ok " << loaded->prepared.hidden_size() << " "
                          << loaded->prepared.num_steps() << " " << loaded->prepared.num_tokens()
                          << "\n";
            } catch (const steermap::Error &e) {
                std::cout << "error " << e.code() << "\n";
            }
        } else if (command == "call") {
            unsigned long long step = 0, n_tokens = 0, len = 0;
            std::string alpha_text, in_path, out_path;
            words >> step >> n_tokens >> alpha_text >> len >> in_path >> out_path;
            if (!loaded) {
                std::cerr << "call without a loaded artifact\n";
                return 1;
            }
            const float alpha = std::strtof(alpha_text.c_str(), nullptr);  // "nan" -> NaN
            std::vector<float> hidden = read_floats(in_path, static_cast<std::size_t>(len));
            try {
                loaded->prepared.apply(loaded->scratch, static_cast<std::size_t>(step), hidden.data(),
                                       hidden.size(), static_cast<std::size_t>(n_tokens), alpha, steered);
                std::cout << "ok " << steered.size();
                for (std::size_t t : steered) std::cout << " " << t;
                std::cout << "\n";
            } catch (const steermap::Error &e) {
                std::cout << "error " << e.code() << "\n";
            }
            write_floats(out_path, hidden);
        } else if (!command.empty() && command[0] != '#') {
            std::cerr << "bad script line: " << line << "\n";
            return 1;
        }
        std::cout.flush();
    }
    return 0;
}

}  // namespace

int main(int argc, char **argv) {
    try {
        if (argc == 3 && std::string(argv[1]) == "--script") {
            if (std::string(argv[2]) == "-") return script(std::cin);
            std::ifstream in(argv[2]);
            if (!in) {
                std::cerr << "cannot open " << argv[2] << "\n";
                return 2;
            }
            return script(in);
        }
        if (argc == 2) return demo(argv[1]);
        std::cerr << "usage: " << argv[0] << " ARTIFACT | --script FILE   (steermap "
                  << steermap::version() << ")\n";
        return 2;
    } catch (const std::exception &e) {
        std::cerr << e.what() << "\n";
        return 1;
    }
}
